"""The speed peer: the engine's algorithm for the paper experiment as a Numba per-episode loop.

Where :mod:`carx_jax.numpy_loop` is what one would write without JAX (the
paper's formulas, explicit solves, the whole control grid), this is the engine's
own algorithm, written out as compiled scalar loops: the plant's substeps
collapsed into the one affine map per agent step that the engine uses (computed
here by the engine's own ``prepare``), the Normal-Gamma filter with the
precision's Cholesky factor updated by rank-one updates and the mean in gain
form (:mod:`carx_jax.agent.belief`), and the control chosen among the few grid
candidates around the roots of the EFE's stationary cubic, with the engine's tie
rules (:func:`carx_jax.agent.efe.act`, ``grid_search="stationary"``). Episodes
run in parallel (``numba.prange``); the kernels live in
:mod:`carx_jax._peer_numba` and are cached on disk by Numba (``cache=True``).

``variant="fast"`` runs :mod:`carx_jax._peer_fast` instead: the same algorithm
written for speed (the precision's inverse by Sherman-Morrison updates, the
moments read off it, the cubic's roots in closed form), which picks the engine's
controls but rounds otherwise in the last bits. ``carx-jax-bench --peer`` checks
both against the engine and times them beside it. Numba is an optional
dependency: ``pip install -e .[bench]``.
"""

from __future__ import annotations

import numpy as np

FIELDS = ("u", "y", "z", "surprise", "efe")


VARIANTS = ("exact", "fast")


def kernels(variant: str = "exact"):
    """The compiled kernels module of ``variant`` (imports numba): ``"exact"``, the engine's arithmetic
    step for step (:mod:`carx_jax._peer_numba`), or ``"fast"``, the same algorithm written for speed
    (:mod:`carx_jax._peer_fast`: Sherman-Morrison inverse, closed-form cubic roots)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    try:
        if variant == "fast":
            from carx_jax import _peer_fast as module
        else:
            from carx_jax import _peer_numba as module
    except ImportError as err:  # numba missing (or broken)
        raise ImportError(f"carx_jax.peer needs numba: pip install -e .[bench] ({err})") from err
    return module


def problem(cfg, name: str) -> dict:
    """Everything the kernel needs for condition ``name`` of ``cfg`` (host arrays, float64).

    Only what the peer implements is accepted: the mass-spring-damper chain without
    process noise, the ``arx_efe`` controller with ``grid_search="stationary"`` and every
    EFE term on, float64.
    """
    import jax

    from carx_jax import controllers, plants
    from carx_jax.agent import belief, efe, roots
    from carx_jax.controllers import arx_efe

    if cfg.dtype != "float64":
        raise NotImplementedError(f"carx_jax.peer runs float64 only (dtype = {cfg.dtype!r})")
    if cfg.plant.name != "msd_chain" or cfg.plant.process_noise_var > 0:
        raise NotImplementedError("carx_jax.peer runs the mass-spring-damper chain without process noise only")
    cond = cfg.condition(name)
    if cond.controller != arx_efe.NAME:
        raise NotImplementedError(f"carx_jax.peer runs the arx_efe controller only (condition {name!r}: "
                                  f"{cond.controller})")
    settings = cfg.settings(name)
    if settings.search != "stationary" or set(settings.efe_terms.names()) != set(efe.TERMS):
        raise NotImplementedError("carx_jax.peer runs grid_search='stationary' with every EFE term on only")
    if settings.topology == "neighbours" or settings.memory_other_u or not all(cfg.plant.motors):
        raise NotImplementedError("carx_jax.peer runs the paper's agents only (coupling full or none, "
                                  "memory_other_u = 0, a motor on every mass)")
    plant = plants.build(cfg.plant, np.float64)
    ctx = cfg.context(name)
    controllers.build(cond.controller, settings, ctx)  # the engine's own checks of the settings
    u_min, u_max = arx_efe._limits(ctx)
    n = plant.signals.n_outputs
    spec = arx_efe.spec_of(settings, n, (u_min, u_max), coupled=True)  # the engine's layout, masked when uncoupled
    mem = spec.memory
    constants = jax.jit(plant.prepare)(plant.params)  # the engine's affine map per agent step
    grid = efe.grid_table(u_min, u_max, settings.n_grid)
    return {
        "phi": np.asarray(constants.phi, np.float64),
        "gamma": np.asarray(constants.gamma, np.float64),
        "init_state": np.asarray(plant.params.init_state, np.float64),
        "obs_std": float(plant.params.obs_noise_std),
        "u_min": float(u_min),
        "u_max": float(u_max),
        "grid": np.ascontiguousarray(grid, np.float64),
        "centred": u_min + u_max == 0,
        "iters": roots.candidate_bisections(settings.n_grid),
        "gather": np.ascontiguousarray(mem.gather_index(), np.int64),
        "features": np.ascontiguousarray(arx_efe.feature_mask(settings, n), np.bool_),
        "j": int(mem.control_index),
        "hist": int(mem.history),
        "mem_u": int(mem.memory_u),
        "log_norm": np.asarray([belief.student_t_log_norm(settings.alpha0 + 0.5 * k) for k in range(cfg.steps)],
                               np.float64),
        "alpha0": float(settings.alpha0),
        "beta0": float(settings.beta0),
        "sqrt_lambda0": float(np.sqrt(np.float64(settings.lambda0))),
        "lambda0": float(settings.lambda0),
        "eta": float(settings.eta),
        "goal_mean": np.asarray(settings.goal_mean, np.float64),
        "goal_var": np.asarray(settings.goal_var, np.float64),
        "scale": 1.0 if settings.efe_form == "paper" else 2.0,
    }


ARGS = ("phi", "gamma", "init_state", "obs_std", "u_min", "u_max", "grid", "centred", "iters", "gather", "features",
        "j", "hist", "mem_u", "log_norm", "alpha0", "beta0", "sqrt_lambda0", "eta", "goal_mean", "goal_var", "scale")
FAST_ARGS = ("phi", "gamma", "init_state", "obs_std", "u_min", "u_max", "grid", "centred", "gather", "features", "j",
             "hist", "mem_u", "log_norm", "alpha0", "beta0", "lambda0", "eta", "goal_mean", "goal_var", "scale")


def run_problem(prob: dict, noise, variant: str = "exact") -> dict[str, np.ndarray]:
    """The episodes of ``noise`` (episodes, steps + 1, agents) under ``prob`` (see :func:`problem`),
    by the kernel of ``variant`` (see :func:`kernels`)."""
    k = kernels(variant)
    noise = np.ascontiguousarray(noise, np.float64)
    e, steps, n = noise.shape[0], noise.shape[1] - 1, noise.shape[2]
    if len(prob["log_norm"]) < steps:
        raise ValueError(f"noise has {steps} steps, the problem was built for {len(prob['log_norm'])}")
    out = {f: np.empty((e, steps, n)) for f in FIELDS}
    k.episodes(noise, *(prob[a] for a in (FAST_ARGS if variant == "fast" else ARGS)), *(out[f] for f in FIELDS))
    return out


def rollout_condition(cfg, name: str, noise, variant: str = "exact") -> dict[str, np.ndarray]:
    """Condition ``name`` of ``cfg`` on ``noise`` (episodes, steps + 1, agents), like
    :func:`carx_jax.episode.rollout_condition`: ``{field: (episodes, steps, agents)}`` for
    ``u``, ``y``, ``z``, ``surprise`` and ``efe``."""
    expected = (cfg.steps + 1, cfg.n_agents)
    if np.ndim(noise) != 3 or tuple(np.shape(noise)[1:]) != expected:
        raise ValueError(f"noise has shape {np.shape(noise)}: must be (episodes, {expected[0]}, {expected[1]})")
    return run_problem(problem(cfg, name), noise, variant)


def run(cfg, noise, variant: str = "exact") -> dict[str, dict[str, np.ndarray]]:
    """Every condition of ``cfg`` on the same ``noise``: ``{condition: fields}`` (``variant``: see :func:`kernels`)."""
    return {name: rollout_condition(cfg, name, noise, variant) for name in cfg.condition_names}


__all__ = ["FIELDS", "VARIANTS", "kernels", "problem", "rollout_condition", "run", "run_problem"]
