"""The planner's projected Newton iterations with the batch on the last axis, for ``carx-jax-bench --newton``.

Under ``vmap`` the batch of problems is the slowest axis of every array, and the kernels of the Newton
direction are scalar code (docs/planning.md, Speed). :func:`newton_last` is the same algorithm as
:func:`carx_jax.agent.optimise.newton` on one agent's causal problem (the Gram form, the held
variables, the modified Cholesky factor, the 16 trial step sizes and the lowest score) written for
arrays whose trailing axis is the batch, every small axis indexed by hand, so that each operation is
elementwise across the batch; :func:`compare` times it against ``vmap(newton)`` on the same problems.
It is a measurement, not the engine's code: it rounds otherwise (XLA fuses it otherwise), so its
plans agree with the planner's to the precision with which J fixes them.
"""

from __future__ import annotations

import time


def batch_last_inputs(pb, gm) -> dict:
    """One agent's problems (K = 1) and their Gram forms, batched on the first axis, as arrays with the
    batch last (the agent axis dropped)."""
    import jax.numpy as jnp

    last = lambda x: jnp.moveaxis(x, 0, -1)  # noqa: E731
    return dict(d=last(pb.d[:, 0]), g=last(pb.g[:, 0]), a=pb.a[:, 0], b=pb.b[:, 0], c=pb.c[:, 0], e=last(pb.e),
                lo=last(pb.lo), hi=last(pb.hi), A=last(gm.A[:, 0]), lin=last(gm.c[:, 0]), s=last(gm.s[:, 0]),
                fixed=last(gm.fixed), upper=last(gm.upper[:, 0]), poly0=gm.poly0, poly1=last(gm.poly1),
                poly2=last(gm.poly2))


def _form(const, lin, upper, v, n):
    """const + 2 lin'v + v'M v over the first n variables from M's upper form, entry by entry (v[i], lin[i],
    upper[i][j] any arrays that broadcast)."""
    total = const
    for i in range(n):
        inner = 2.0 * lin[i] + upper[i][i] * v[i]
        for j in range(i + 1, n):
            inner = inner + upper[i][j] * v[j]
        total = total + v[i] * inner
    return total


def newton_last(X: dict, v0, steps: int, prefix: tuple[int, ...], line_search: int):
    """``steps`` projected Newton iterations from v0 (P, batch) on :func:`batch_last_inputs`' problems."""
    import jax
    import jax.numpy as jnp

    from carx_jax.agent.optimise import TRIAL_LANES, lowest, pivot_floor
    from carx_jax.agent.problem import _log_of_factors
    from carx_jax.linalg import cho_solve, cholesky

    p, h = v0.shape[0], len(prefix)
    sizes = [2.0 ** -k for k in range(line_search)] + [0.0]
    sizes += [0.0] * (-len(sizes) % TRIAL_LANES if len(sizes) > TRIAL_LANES // 2 else 0)
    scale = jnp.asarray(sizes, v0.dtype)[:, None]  # (trials, 1)
    d, g, a, b, c, e, lo, hi = (X[k] for k in ("d", "g", "a", "b", "c", "e", "lo", "hi"))
    A, lin, s, fixed, up = (X[k] for k in ("A", "lin", "s", "fixed", "upper"))

    def body(_, v):
        vs = [v[i] for i in range(p)]
        res, ys, r = [], [], []
        for t, n in enumerate(prefix):
            rt = d[t]
            for k in range(n):
                rt = rt + g[t, k] * vs[k]
            yt = []
            for i in range(n):
                acc = lin[t, i]
                for k in range(n):
                    acc = acc + A[t, i, k] * vs[k]
                yt.append(acc)
            q = s[t]
            for i in range(n):
                q = q + (lin[t, i] + yt[i]) * vs[i]
            res.append(rt)
            ys.append(yt)
            r.append(1.0 + jnp.maximum(q, 0.0))
        w = [2.0 * b - 2.0 * c / rt for rt in r]
        u = [4.0 * c / (rt * rt) for rt in r]
        grad = []
        for i in range(p):
            acc = 2.0 * e[i] * vs[i]
            for t, n in enumerate(prefix):
                acc = acc + 2.0 * a * res[t] * g[t, i] + (w[t] * ys[t][i] if i < n else 0.0)
            grad.append(acc)
        hess = [[None] * (i + 1) for i in range(p)]
        for i in range(p):
            for j in range(i + 1):
                acc = fixed[i, j]
                for t, n in enumerate(prefix):
                    if i < n:
                        acc = acc + w[t] * A[t, i, j] + u[t] * (ys[t][i] * ys[t][j])
                hess[i][j] = acc
        free = [~(((vs[i] <= lo[i]) & (grad[i] > 0)) | ((vs[i] >= hi[i]) & (grad[i] < 0))) for i in range(p)]
        m = [[jnp.where(free[i] & free[j], hess[i][j], 1.0 if i == j else 0.0) for j in range(i + 1)] for i in range(p)]
        sol = cho_solve(cholesky(m, pivot_floor([hess[i][i] for i in range(p)])),
                        [jnp.where(free[i], grad[i], 0.0) for i in range(p)])
        step = [jnp.where(free[i], sol[i], grad[i]) for i in range(p)]
        trial = [jnp.clip(vs[i][None] - scale * step[i][None], lo[i][None], hi[i][None]) for i in range(p)]
        qs = [jnp.maximum(_form(s[t][None], [lin[t, i][None] for i in range(n)],
                                [[up[t, i, j][None] for j in range(n)] for i in range(n)], trial, n), 0.0)
              for t, n in enumerate(prefix)]
        logs = _log_of_factors(qs) if h > 1 else jnp.log1p(qs[0])
        score = _form(X["poly0"][None], [X["poly1"][i][None] for i in range(p)],
                      [[X["poly2"][i, j][None] for j in range(p)] for i in range(p)], trial, p) - c[None] * logs
        return lowest(score, jnp.stack(trial, 1))[1]

    return jax.lax.fori_loop(0, steps, body, v0)


def compare(problems: int = 3072, horizon: int = 5, dim: int = 7, seed: int = 0, rounds: int = 9) -> dict:
    """``vmap(newton)`` and :func:`newton_last` on the same ``problems`` random causal problems (one start
    each, the planner's default iterations and step sizes, both compiled with the planner's CPU
    options), best of ``rounds`` alternating calls: ns per problem-iteration, and how far the plans' J
    differ (relative)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from carx_jax.agent.optimise import PlanSpec, newton
    from carx_jax.agent.plan import CPU_COMPILE_OPTIONS
    from carx_jax.agent.problem import causal_prefix, gram, value
    from carx_jax.bench_newton import random_problems
    from carx_jax.engine.program import compile_run

    spec = PlanSpec(horizon=horizon)
    pb, warm = random_problems(problems, horizon, dim, seed)
    prefix = causal_prefix(jax.tree.map(lambda x: x[0], pb))
    gm = jax.jit(jax.vmap(gram))(pb)
    X, v_last = batch_last_inputs(pb, gm), jnp.moveaxis(warm, 0, -1)

    def first(pb, gm, v):
        return jax.vmap(lambda p, gg, vv: newton(p, vv, spec.steps, spec.line_search, gg, prefix))(pb, gm, v)

    platform = jax.devices()[0].platform
    f_first = compile_run(jax.jit(first).lower(pb, gm, warm), CPU_COMPILE_OPTIONS, platform)
    f_last = compile_run(jax.jit(lambda X, v: newton_last(X, v, spec.steps, prefix, spec.line_search)).lower(X, v_last),
                         CPU_COMPILE_OPTIONS, platform)
    plans = np.asarray(f_first(pb, gm, warm)), np.asarray(f_last(X, v_last)).T
    j = [np.asarray(jax.jit(jax.vmap(value))(pb, jnp.asarray(v))) for v in plans]
    times: tuple[list, list] = ([], [])
    for _ in range(rounds):
        for k, call in enumerate((lambda: f_first(pb, gm, warm), lambda: f_last(X, v_last))):
            t = time.perf_counter()
            jax.block_until_ready(call())
            times[k].append(time.perf_counter() - t)
    ns = [min(v) / (problems * spec.steps) * 1e9 for v in times]
    lo, hi = np.asarray(pb.lo), np.asarray(pb.hi)
    return {"problems": problems, "vmap_ns_per_problem_iteration": ns[0], "batch_last_ns_per_problem_iteration": ns[1],
            "batch_last_speedup": ns[0] / ns[1], "max_rel_diff_j": float(np.max(np.abs(j[1] - j[0]) / np.abs(j[0]))),
            "batch_last_inside_limits": bool(np.all((plans[1] >= lo) & (plans[1] <= hi)))}


__all__ = ["batch_last_inputs", "compare", "newton_last"]
