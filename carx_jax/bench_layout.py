"""``carx-jax-bench --layout``: the paper agent's belief update and control choice with the episodes
first (under ``vmap``, as the engine runs them) against the episodes last, on one core.

Under ``vmap`` over episodes the batch is the slowest axis of every array, so a kernel that reads
the entries of each episode's small vectors and matrices reads them at a stride (see
docs/benchmark.md, "Scalar code"). The agent's functions index their small axes first, so they also
run unchanged on arrays with the batch on the trailing axes. This times, for ``lanes`` agents side
by side over ``steps`` scanned steps, best of ``rounds`` alternating warm calls:

* ``observe``: :func:`carx_jax.agent.belief.observe` (the substitutions, the gain-form mean, the
  factor's rank-one update) with the episodes first (``vmap``), last (called directly), and first
  but transposed to last around the update inside each step;
* ``act``: :func:`carx_jax.agent.efe.act` with the default stationary search, first and last;
* ``step``: the two in one scanned step (the update, then the choice on the new belief), first and
  last: what an agent step of an engine with the episodes last would cost at best (its plant, noise,
  memories and records not counted);
* ``step_inverse``: the same step with the fast peer's filter (the precision's inverse kept by
  Sherman-Morrison updates, the choice's moments read off it), episodes first: what the peer's
  cheaper algorithm costs in XLA's code (not the engine's filter: the same controls, other round-off);

and checks that every layout gives the same bits. Where numba is installed (the ``bench`` extra) it
also times the fast Numba peer (:mod:`carx_jax._peer_fast`) on the same core, one thread, the
paper's coupled condition whole (plant and records included) with ``lanes / 2`` episodes: issue 13's
warm target (1.5x the peer) needs an engine whose whole agent step costs under two thirds of the
peer's, and the ``step`` rows say how near the agent's arithmetic alone comes to that. The engine's
own coupled condition is timed the same way (one device, the same episodes, everything counted).

The coupled agent's regressor (D = 6, the control in slot 2), the paper's limits, grid and goal
variance; random beliefs and regressors (a fixed seed).
It runs in a process of its own pinned to one core, with one XLA device.

Writes ``layout.json`` into ``--out``. ``python -m carx_jax.bench_layout --help`` runs it alone.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

from carx_jax.bench_newton import _one_device, _pin_one_core

DIM = 6  # the coupled agent's regressor: own outputs, the other's outputs, controls
CONTROL = 2  # the current control's slot in it


def _inputs(lanes: int, steps: int, seed: int):
    import numpy as np

    rng = np.random.default_rng(seed)
    a = rng.standard_normal((lanes, DIM, DIM))
    chol = np.linalg.cholesky(a @ a.transpose(0, 2, 1) + DIM * np.eye(DIM))
    xs = 0.3 * rng.standard_normal((steps, lanes, DIM))
    return {
        "mean": 0.3 * rng.standard_normal((lanes, DIM)), "chol": chol, "alpha": np.full(lanes, 3.0),
        "beta": np.full(lanes, 2.0), "xs": xs, "ys": rng.standard_normal((steps, lanes)),
        "x0": np.where(np.arange(DIM) == CONTROL, 0.0, xs),  # the choice's regressors: 0 in the control slot
    }


def _observe_inverse(mean, cov, alpha, beta, x, y):
    """The Normal-Gamma update with the precision's inverse ``cov`` kept by a Sherman-Morrison rank-one
    update (the fast peer's filter, not the engine's): (mean, cov, alpha, beta), the predictive scale."""
    from carx_jax import linalg

    k = linalg.matvec(cov, x)  # Lambda^-1 x
    denom = 1.0 + linalg.dot(x, k)
    err = y - linalg.dot(mean, x)
    g = k / denom
    return (mean + g * err, cov - g[:, None] * k[None, :], alpha + 0.5, beta + 0.5 * err * err / denom), \
        beta / alpha * denom


def _choose_inverse(mean, cov, alpha, beta, x0, params, limits, n_grid):
    """:func:`carx_jax.agent.efe.act`'s stationary search with the moments read off the inverse
    (q0 = x0' cov x0, w = (cov x0)_j, p = cov_jj) instead of a forward substitution: (u, J, pred_var)."""
    from carx_jax import linalg
    from carx_jax.agent import belief, efe

    w = linalg.matvec(cov, x0)
    mom = efe.Moments(m0=linalg.dot(mean, x0), s=mean[CONTROL], q0=linalg.dot(x0, w), w=w[CONTROL],
                      p=cov[CONTROL, CONTROL])
    u, info = efe.act_on_moments(mom, belief.NormalGamma(mean, None, alpha, beta), limits, params, n_grid=n_grid,
                                 search="stationary")
    return u, info.efe, info.pred_var


def programs(lanes: int, steps: int, seed: int = 0) -> dict:
    """name -> (compiled program, its arguments, the output compared across layouts)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from carx_jax.agent import belief, efe

    inp = _inputs(lanes, steps, seed)
    limits, n_grid = (-1.0, 1.0), 999
    params = efe.EFEParams(goal_mean=jnp.full(lanes, 0.5), goal_var=jnp.full(lanes, 1e-2),
                           eta=jnp.full(lanes, 1e-3))

    def observe_first(mean, chol, alpha, beta, xs, ys):
        def body(c, xy):
            post, pred = jax.vmap(belief.observe)(belief.NormalGamma(*c), *xy)
            return tuple(post), pred.scale2
        return jax.lax.scan(body, (mean, chol, alpha, beta), (xs, ys))

    def observe_last(mean, chol, alpha, beta, xs, ys):  # mean (D, lanes), chol (D, D, lanes), xs (steps, D, lanes)
        def body(c, xy):
            post, pred = belief.observe(belief.NormalGamma(*c), *xy)
            return tuple(post), pred.scale2
        return jax.lax.scan(body, (mean, chol, alpha, beta), (xs, ys))

    def observe_transposed(mean, chol, alpha, beta, xs, ys):
        def body(c, xy):
            m, L, a, b = c
            post, pred = belief.observe(belief.NormalGamma(m.T, L.transpose(1, 2, 0), a, b), xy[0].T, xy[1])
            return (post.mean.T, post.chol.transpose(2, 0, 1), post.alpha, post.beta), pred.scale2
        return jax.lax.scan(body, (mean, chol, alpha, beta), (xs, ys))

    def choose(bel, x0, p):
        u, info = efe.act(bel, x0, CONTROL, limits, p, n_grid=n_grid, search="stationary")
        return u, info.efe, info.pred_var

    others = jnp.arange(DIM) != CONTROL  # the slots a choice may move (the control's stays 0)

    def act_first(mean, chol, alpha, beta, x0s):
        def body(shift, x0):  # each step's choice moves the next step's regressors (no step is hoisted)
            out = jax.vmap(choose)(belief.NormalGamma(mean, chol, alpha, beta), x0 + shift[:, None] * others,
                                   params)
            return shift + 1e-3 * out[0], out
        return jax.lax.scan(body, jnp.zeros(lanes), x0s)[1]

    def act_last(mean, chol, alpha, beta, x0s):
        def body(shift, x0):
            out = choose(belief.NormalGamma(mean, chol, alpha, beta), x0 + shift[None] * others[:, None], params)
            return shift + 1e-3 * out[0], out
        return jax.lax.scan(body, jnp.zeros(lanes), x0s)[1]

    def step_first(mean, chol, alpha, beta, xs, ys, x0s):
        def body(c, xyx):
            shift, bel = c[0], belief.NormalGamma(*c[1:])
            x, y, x0 = xyx
            post, pred = jax.vmap(belief.observe)(bel, x, y)
            out = jax.vmap(choose)(post, x0 + shift[:, None] * others, params)
            return (shift + 1e-3 * out[0],) + tuple(post), (pred.scale2,) + out
        return jax.lax.scan(body, (jnp.zeros(lanes), mean, chol, alpha, beta), (xs, ys, x0s))[1]

    def step_last(mean, chol, alpha, beta, xs, ys, x0s):
        def body(c, xyx):
            shift, bel = c[0], belief.NormalGamma(*c[1:])
            x, y, x0 = xyx
            post, pred = belief.observe(bel, x, y)
            out = choose(post, x0 + shift[None] * others[:, None], params)
            return (shift + 1e-3 * out[0],) + tuple(post), (pred.scale2,) + out
        return jax.lax.scan(body, (jnp.zeros(lanes), mean, chol, alpha, beta), (xs, ys, x0s))[1]

    def step_inverse(mean, cov, alpha, beta, xs, ys, x0s):
        def one(mean, cov, alpha, beta, x, y, x0, p):
            post, scale2 = _observe_inverse(mean, cov, alpha, beta, x, y)
            return post, (scale2,) + _choose_inverse(*post, x0, p, limits, n_grid)

        def body(c, xyx):
            x, y, x0 = xyx
            post, out = jax.vmap(one)(*c[1:], x, y, x0 + c[0][:, None] * others, params)
            return (c[0] + 1e-3 * out[1],) + post, out
        return jax.lax.scan(body, (jnp.zeros(lanes), mean, cov, alpha, beta), (xs, ys, x0s))[1]

    first = (inp["mean"], inp["chol"], inp["alpha"], inp["beta"])
    chol = inp["chol"]
    cov = np.linalg.inv(chol @ chol.transpose(0, 2, 1))  # the prior precision L L' inverted once, on the host
    last = (inp["mean"].T.copy(), inp["chol"].transpose(1, 2, 0).copy(), inp["alpha"], inp["beta"])
    xs_last, x0_last = inp["xs"].transpose(0, 2, 1).copy(), inp["x0"].transpose(0, 2, 1).copy()
    cases = {
        "observe_first": (observe_first, first + (inp["xs"], inp["ys"])),
        "observe_last": (observe_last, last + (xs_last, inp["ys"])),
        "observe_transposed": (observe_transposed, first + (inp["xs"], inp["ys"])),
        "act_first": (act_first, first + (inp["x0"],)),
        "act_last": (act_last, last + (x0_last,)),
        "step_first": (step_first, first + (inp["xs"], inp["ys"], inp["x0"])),
        "step_last": (step_last, last + (xs_last, inp["ys"], x0_last)),
        "step_inverse": (step_inverse, (inp["mean"], cov, inp["alpha"], inp["beta"], inp["xs"], inp["ys"], inp["x0"])),
    }
    return {name: (jax.jit(f).lower(*args).compile(), args) for name, (f, args) in cases.items()}


def _outputs(name: str, out) -> list:
    """The compared outputs in the episodes-first layout: the predictive scales and the posterior's
    mean and factor (observe); the controls, their J and predictive variances (act); the predictive
    scales, controls, J and predictive variances (step)."""
    import numpy as np

    if name.startswith("observe"):
        (mean, chol, _, _), scale2 = out
        if name == "observe_last":
            mean, chol = np.asarray(mean).T, np.asarray(chol).transpose(2, 0, 1)
        return [np.asarray(scale2), np.asarray(mean), np.asarray(chol)]
    return [np.asarray(x) for x in out]


def _best_warm(call, rounds: int) -> float:
    """The best of ``rounds`` timed calls after an untimed first one (which compiles)."""
    call()
    best = float("inf")
    for _ in range(rounds):
        t = time.perf_counter()
        call()
        best = min(best, time.perf_counter() - t)
    return best


def peer_on_this_core(episodes: int, steps: int, rounds: int) -> dict | None:
    """The fast Numba peer's coupled condition (``episodes`` episodes of ``steps`` steps, one thread), best
    of ``rounds`` warm calls: ns per agent step, the whole episode counted. None without numba."""
    try:
        import numba
    except ImportError:
        return None
    import dataclasses

    from carx_jax import bench, bench_peer, peer

    cfg = dataclasses.replace(bench._cfg(episodes, steps), conditions=("coupled",))
    prob, noise = peer.problem(cfg, "coupled"), bench_peer._peer_noise(cfg)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        best = _best_warm(lambda: peer.run_problem(prob, noise, "fast"), rounds)  # the first compiles or loads
    finally:
        numba.set_num_threads(threads)
    return {"episodes": episodes, "threads": 1, "best_s": best,
            "ns_per_agent_step": best / (episodes * steps * cfg.n_agents) * 1e9}


def engine_on_this_core(episodes: int, steps: int, rounds: int) -> dict:
    """The engine's coupled condition (:func:`carx_jax.montecarlo.run`, ``episodes`` episodes of ``steps``
    steps, this process's one device), best of ``rounds`` warm calls: ns per agent step, everything counted
    (noise, plant, records, statistics)."""
    import dataclasses

    from carx_jax import bench, montecarlo

    cfg = dataclasses.replace(bench._cfg(episodes, steps), conditions=("coupled",))
    best = _best_warm(lambda: montecarlo.run(cfg), rounds)  # the first call compiles
    return {"episodes": episodes, "best_s": best, "ns_per_agent_step": best / (episodes * steps * cfg.n_agents) * 1e9}


def measure(lanes: int = 1008, steps: int = 90, rounds: int = 7, seed: int = 0, whole_steps: bool = True) -> dict:
    """Compile, check and time the eight programs and, with ``whole_steps``, the engine's and (where numba is
    installed) the fast peer's whole coupled steps on this core (see the module)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    progs = programs(lanes, steps, seed)
    outs = {name: _outputs(name, f(*args)) for name, (f, args) in progs.items()}
    same = {
        "observe_last": all(np.array_equal(a, b) for a, b in zip(outs["observe_first"], outs["observe_last"])),
        "observe_transposed": all(np.array_equal(a, b)
                                  for a, b in zip(outs["observe_first"], outs["observe_transposed"])),
        "act_last": all(np.array_equal(a, b) for a, b in zip(outs["act_first"], outs["act_last"])),
        "step_last": all(np.array_equal(a, b) for a, b in zip(outs["step_first"], outs["step_last"])),
    }
    # the inverse's filter rounds otherwise: the same controls, and J within round-off
    inverse = {"controls_differ": int(np.sum(outs["step_inverse"][1] != outs["step_first"][1])),
               "controls": int(outs["step_first"][1].size),
               "max_rel_diff_efe": float(np.max(np.abs(outs["step_inverse"][2] - outs["step_first"][2])
                                                / np.abs(outs["step_first"][2])))}
    times: dict = {name: [] for name in progs}
    for _ in range(rounds):
        for name, (f, args) in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            times[name].append(time.perf_counter() - t)
    ns = {name: min(v) / (steps * lanes) * 1e9 for name, v in times.items()}
    fast = peer_on_this_core(max(lanes // 2, 1), steps, rounds) if whole_steps else None
    extra = {"engine": engine_on_this_core(max(lanes // 2, 1), steps, rounds)} if whole_steps else {}
    if fast is not None:
        # the target's bound: an engine at 1.5x the peer has 1/1.5 of its time per agent step, all in
        extra |= {"peer_fast": fast, "target_ns_per_agent_step": fast["ns_per_agent_step"] / 1.5,
                 "step_last_over_target": ns["step_last"] / (fast["ns_per_agent_step"] / 1.5)}
    return {
        "device": str(jax.devices()[0]), "jax": jax.__version__, "lanes": lanes, "steps": steps, "rounds": rounds,
        "dim": DIM, "ns_per_lane_step": ns, "same_bits_as_episodes_first": same, "inverse_against_first": inverse,
        "speedup_episodes_last": {"observe": ns["observe_first"] / ns["observe_last"],
                                  "observe_transposed": ns["observe_first"] / ns["observe_transposed"],
                                  "act": ns["act_first"] / ns["act_last"],
                                  "step": ns["step_first"] / ns["step_last"],
                                  "step_inverse_over_first": ns["step_first"] / ns["step_inverse"]},
        **extra,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m carx_jax.bench_layout", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    parser.add_argument("--lanes", type=int, default=1008, help="agents side by side (default 1008: a chunk's "
                                                                 "504 episodes x 2 agents on one device)")
    parser.add_argument("--steps", type=int, default=90, help="scanned steps per call (default 90)")
    parser.add_argument("--rounds", type=int, default=7, help="alternating warm calls (default 7)")
    args = parser.parse_args(argv)
    for name in ("lanes", "steps", "rounds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: {getattr(args, name)} is not an integer >= 1")
    core = _pin_one_core()
    _one_device()
    result = measure(args.lanes, args.steps, args.rounds)
    result["pinned_core"] = core
    from carx_jax import io

    out = pathlib.Path(args.out)
    io.write_json(out / "layout.json", json.loads(json.dumps(result)))
    ns, same = result["ns_per_lane_step"], result["same_bits_as_episodes_first"]
    where = f"core {core}" if core is not None else "all cores (this OS cannot pin a process)"
    print(f"carx-jax-bench --layout on {result['device']} ({where}): {args.lanes} lanes x {args.steps} steps, "
          f"best of {args.rounds}, ns per lane and step")
    for what in ("observe", "act", "step"):
        row = [f"episodes first {ns[what + '_first']:.1f}", f"last {ns[what + '_last']:.1f}"
               f" ({ns[what + '_first'] / ns[what + '_last']:.2f}x, same bits: {same[what + '_last']})"]
        if what == "observe":
            row.append(f"first, transposed around it {ns['observe_transposed']:.1f}"
                       f" (same bits: {same['observe_transposed']})")
        print(f"  {what:8s} " + "; ".join(row))
    inv = result["inverse_against_first"]
    print(f"  step, the fast peer's filter (the precision's inverse by Sherman-Morrison, episodes first) "
          f"{ns['step_inverse']:.1f} ({ns['step_first'] / ns['step_inverse']:.2f}x the engine's; controls differ: "
          f"{inv['controls_differ']} of {inv['controls']}, J within {inv['max_rel_diff_efe']:.1e} relative)")
    if "engine" in result:
        print(f"  the engine, this core, its whole coupled condition ({result['engine']['episodes']} episodes): "
              f"{result['engine']['ns_per_agent_step']:.1f} ns per agent step")
    if "peer_fast" in result:
        print(f"  the fast Numba peer, one thread, its whole coupled episode: "
              f"{result['peer_fast']['ns_per_agent_step']:.1f} ns per agent step; issue 13's target (1.5x it) "
              f"leaves {result['target_ns_per_agent_step']:.1f} ns for a whole agent step, and the step "
              f"alone, episodes last, takes {result['step_last_over_target']:.2f}x that")
    else:
        print("  (numba is not installed: the peer on this core not timed; pip install -e .[bench])")
    print(f"wrote {out / 'layout.json'}", flush=True)
    return 0


def run_in_new_process(out: pathlib.Path, lanes: int) -> int:
    """``carx-jax-bench --layout``: :func:`main` in a process of its own (pinned before JAX starts)."""
    return subprocess.run([sys.executable, "-m", "carx_jax.bench_layout", "--out", str(out),
                           "--lanes", str(lanes)]).returncode


if __name__ == "__main__":
    sys.exit(main())
