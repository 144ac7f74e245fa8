"""``carx-jax-bench --newton``: the planner's Newton iterations alone, on one core, against the core's peak.

The planning agents' time is nearly all in :func:`carx_jax.agent.optimise.minimise` (projected
Newton from several starts). This measures it apart from the episode loop, where the VM's noise
is smallest: a batch of random causal problems (one agent's own problem at horizon H: step t
depends on the plan's first t + 1 controls), ``jit(vmap(minimise))`` with the planner's default
settings, compiled with the options the engine gives the planner's runs
(:data:`carx_jax.agent.plan.CPU_COMPILE_OPTIONS`), the best and median of alternating warm calls
with ``steps`` iterations and with none (the difference is the iterations' own time), XLA's count
of floating-point operations per
problem-iteration (its cost analysis, the same difference), and a float64 matrix product on the
same core as the reference for what the core can do. It runs in a process of its own pinned to
one core (where the OS allows it), so that XLA's threads cannot spread over the host. The same
iterations written for a trailing batch axis (:mod:`carx_jax.bench_newton_last`) are timed beside
``vmap``'s.

Writes ``newton.json`` into ``--out``. ``python -m carx_jax.bench_newton --help`` runs it alone.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

ROUNDS = 15  # alternating warm calls of each program
MATMUL_SIZE = 1000  # the reference product: 2 n^3 floating-point operations
_COUNT = "--xla_force_host_platform_device_count"


def _pin_one_core() -> int | None:
    """Pin this process to its first allowed core (before JAX starts its threads); the core, or None."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def random_problems(n: int, horizon: int, dim: int, seed: int):
    """``n`` random causal problems (one agent, horizon H, regressors of ``dim`` entries, controls in
    [-1, 1]) as one batched :class:`carx_jax.agent.problem.Problem`, and ``n`` warm plans."""
    import jax.numpy as jnp
    import numpy as np

    from carx_jax.agent.problem import Problem

    rng = np.random.default_rng(seed)
    later = np.arange(horizon)[None, :] > np.arange(horizon)[:, None]  # (t, p): control p comes after step t
    g = np.where(later[None, None], 0.0, rng.standard_normal((n, 1, horizon, horizon)))
    F = np.where(later[None, None, :, None, :], 0.0, rng.standard_normal((n, 1, horizon, dim, horizon)))
    ones = np.ones((n, horizon))
    pb = Problem(d=rng.standard_normal((n, 1, horizon)), g=g, f=rng.standard_normal((n, 1, horizon, dim)), F=F,
                 a=rng.uniform(0.1, 2.0, (n, 1)), b=rng.uniform(0.01, 1.0, (n, 1)), c=rng.uniform(0.2, 1.0, (n, 1)),
                 e=rng.uniform(0.0, 0.1, (n, horizon)), lo=-ones, hi=ones)
    return Problem(*(jnp.asarray(x) for x in pb)), jnp.asarray(rng.uniform(-1.0, 1.0, (n, horizon)))


def _one_device(environ=os.environ) -> None:
    """One XLA host device (the measurement is of one core), other XLA flags kept; before JAX's backend starts."""
    flags = [f for f in environ.get("XLA_FLAGS", "").split() if not f.startswith(f"{_COUNT}=")]
    environ["XLA_FLAGS"] = " ".join(flags + [f"{_COUNT}=1"])


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", float("nan")))


def per_iteration(with_s: float, without_s: float, count: int) -> float:
    """Seconds per problem-iteration from the best call with the iterations and the best without them.

    Raises ValueError where the calls with the iterations were no slower than those without: the batch
    is then too small for the timer and the clock's noise, and a ratio of two noises is no figure."""
    if not with_s > without_s:
        raise ValueError(f"the calls with the Newton iterations ({with_s:.3g} s) were no slower than those without "
                         f"them ({without_s:.3g} s): too little work to time; use --problems of 64 or more")
    return (with_s - without_s) / count


def measure(problems: int = 512, horizon: int = 5, dim: int = 7, seed: int = 0, rounds: int = ROUNDS) -> dict:
    """Time the planner's Newton iterations on ``problems`` random causal problems (see the module)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from carx_jax import bench_newton_last
    from carx_jax.agent.optimise import PlanSpec, minimise
    from carx_jax.agent.plan import CPU_COMPILE_OPTIONS
    from carx_jax.agent.problem import causal_prefix
    from carx_jax.engine.program import compile_run

    pb, warm = random_problems(problems, horizon, dim, seed)
    spec = PlanSpec(horizon=horizon)
    prefix = causal_prefix(jax.tree.map(lambda x: x[0], pb))
    programs = {}
    for steps in (spec.steps, 0):
        one = spec._replace(steps=steps)
        low = jax.jit(jax.vmap(lambda p, w, one=one: minimise(p, w, one, prefix=prefix))).lower(pb, warm)
        # compiled as the engine compiles the planner's runs (its CPU options)
        programs[steps] = compile_run(low, CPU_COMPILE_OPTIONS, jax.devices()[0].platform)
        programs[steps](pb, warm).block_until_ready()
    times: dict = {k: [] for k in programs}
    for _ in range(rounds):
        for k, f in programs.items():
            t = time.perf_counter()
            f(pb, warm).block_until_ready()
            times[k].append(time.perf_counter() - t)
    count = problems * spec.restarts * spec.steps  # problem-iterations of one call
    best = {k: min(v) for k, v in times.items()}
    per_iteration_s = per_iteration(best[spec.steps], best[0], count)
    flops = (_flops(programs[spec.steps]) - _flops(programs[0])) / count
    a = jnp.asarray(np.random.default_rng(seed).standard_normal((MATMUL_SIZE, MATMUL_SIZE)))
    product = jax.jit(lambda x: x @ x)
    product(a).block_until_ready()
    product_s = []
    for _ in range(3):
        t = time.perf_counter()
        product(a).block_until_ready()
        product_s.append(time.perf_counter() - t)
    peak = 2.0 * MATMUL_SIZE ** 3 / min(product_s) / 1e9
    achieved = flops / per_iteration_s / 1e9
    return {
        "device": str(jax.devices()[0]), "jax": jax.__version__, "problems": problems, "horizon": horizon,
        "restarts": spec.restarts, "newton_steps": spec.steps, "line_search": spec.line_search, "rounds": rounds,
        "call_s": {"best": best[spec.steps], "median": float(np.median(times[spec.steps]))},
        "no_iterations_s": {"best": best[0], "median": float(np.median(times[0]))},
        "ns_per_problem_iteration": per_iteration_s * 1e9,
        "flops_per_problem_iteration": flops,
        "gflops": achieved,
        "matmul_gflops": peak,
        "share_of_matmul": achieved / peak,
        # the same iterations with the batch on the last axis (one start per problem, both layouts)
        "batch_last": bench_newton_last.compare(problems * spec.restarts, horizon, dim, seed, min(rounds, 9)),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m carx_jax.bench_newton", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    parser.add_argument("--problems", type=int, default=512, help="random causal problems per call (default 512)")
    parser.add_argument("--rounds", type=int, default=ROUNDS, help=f"alternating warm calls (default {ROUNDS})")
    args = parser.parse_args(argv)
    for name in ("problems", "rounds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: {getattr(args, name)} is not an integer >= 1")
    core = _pin_one_core()
    _one_device()
    try:
        result = measure(args.problems, rounds=args.rounds)
    except ValueError as err:  # nothing is written
        print(f"carx-jax-bench --newton: {err}", file=sys.stderr, flush=True)
        return 2
    result["pinned_core"] = core
    from carx_jax import io

    out = pathlib.Path(args.out)
    io.write_json(out / "newton.json", json.loads(json.dumps(result)))
    where = f"core {core}" if core is not None else "all cores (this OS cannot pin a process)"
    print(f"carx-jax-bench --newton on {result['device']} ({where}): {args.problems} problems x "
          f"{result['restarts']} starts x {result['newton_steps']} Newton iterations, H = {result['horizon']}\n"
          f"  a call {1e3 * result['call_s']['best']:.1f} ms (median {1e3 * result['call_s']['median']:.1f}), "
          f"without the iterations {1e3 * result['no_iterations_s']['best']:.1f} ms\n"
          f"  {result['ns_per_problem_iteration']:.0f} ns and {result['flops_per_problem_iteration']:.0f} "
          f"floating-point operations per problem-iteration: {result['gflops']:.2f} GFlop/s, "
          f"{100 * result['share_of_matmul']:.1f}% of a float64 matrix product's {result['matmul_gflops']:.1f} "
          f"GFlop/s on the same core", flush=True)
    last = result["batch_last"]
    print(f"  the same iterations, one start per problem ({last['problems']} problems): under vmap "
          f"{last['vmap_ns_per_problem_iteration']:.0f} ns, with the batch last (every operation elementwise "
          f"across it) {last['batch_last_ns_per_problem_iteration']:.0f} ns ({last['batch_last_speedup']:.2f}x; "
          f"J within {last['max_rel_diff_j']:.1e} relative)\nwrote {out / 'newton.json'}", flush=True)
    return 0


def run_in_new_process(out: pathlib.Path, problems: int) -> int:
    """``carx-jax-bench --newton``: :func:`main` in a process of its own (pinned before JAX starts)."""
    return subprocess.run([sys.executable, "-m", "carx_jax.bench_newton", "--out", str(out),
                           "--problems", str(problems)]).returncode


if __name__ == "__main__":
    sys.exit(main())
