"""One episode as a pure function of its noise: a plant, a controller and the goal, under ``lax.scan``.

Step k = 1..T of an episode:

  1. y_k is the reading (y_1 from the initial state, with ``noise[0]``);
  2. the controller reads y_k and returns u_k and its per-step ``info``;
  3. y_k is scored against the task's goal: goal_nll = -log N(y_k; m*, v*);
  4. the plant runs one agent step with u_k held (and the process noise w_k,
     when the plant has any); z_k are its true outputs, and y_{k+1} is read
     with ``noise[k]``.

The loop knows nothing of what the controller or the plant compute. Episode e's
noise is drawn from ``fold_in(key(seed), e)``: a result never depends on how
many episodes run together, and every condition of a run sees the same noise
(common random numbers). Process noise and controller keys come from
``fold_in`` of the same episode key, so the observation noise is the same with
or without them.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import controllers, plants
from carx_jax.types import Array, Trajectory

#: ``fold_in(episode_key, stream)`` streams beside the observation noise (drawn from the episode key itself).
DISTURBANCE_STREAM, CONTROLLER_STREAM = 1, 2


class Goal(NamedTuple):
    """The task's goal prior per output (traced): every condition is scored against it."""

    mean: Array
    var: Array


def gaussian_nll(y: Array, mean: Array, var: Array) -> Array:
    """-log N(y; mean, var): how far a reading is from the goal prior (lower is better)."""
    return 0.5 * jnp.log(2.0 * jnp.pi * var) + 0.5 * (y - mean) ** 2 / var


class Carry(NamedTuple):
    state: Any  # plant state
    y: Array  # (outputs,) reading y_k, not yet acted on
    ctrl: Any  # controller state


class Step(NamedTuple):
    """What one step records: y_k, u_k, the true outputs z_k after the plant ran, the goal
    NLL of y_k, and the controller's own ``info``."""

    y: Array
    u: Array
    z: Array
    goal_nll: Array
    info: Any


class EpisodeFunctions(NamedTuple):
    prepare: Callable  # plant params -> plant constants (hoisted out of the time loop)
    start: Callable  # (plant params, controller params, noise[0]) -> Carry
    step: Callable  # (plant params, constants, controller params, goal, carry, noise_next, w, key) -> (Carry, Step)


def episode_functions(plant: plants.Plant, controller: controllers.Controller) -> EpisodeFunctions:
    """One episode of ``plant`` under ``controller`` as ``prepare``, ``start`` and ``step``."""

    def start(pp, cp, noise0: Array) -> Carry:
        state0 = plant.init(pp)
        y0 = plant.observe(pp, state0, noise0)
        return Carry(state=state0, y=y0, ctrl=controller.init(cp, y0))

    def step(pp, constants, cp, goal: Goal, carry: Carry, noise_next: Array, w, key) -> tuple[Carry, Step]:
        y = carry.y
        ctrl, u, info = controller.step(cp, carry.ctrl, y, key)
        state = plant.step(constants, carry.state, u, w)
        out = Step(y=y, u=u, z=plant.observe(pp, state, jnp.zeros_like(y)), goal_nll=gaussian_nll(y, goal.mean, goal.var),
                   info=info)
        return Carry(state=state, y=plant.observe(pp, state, noise_next), ctrl=ctrl), out

    return EpisodeFunctions(plant.prepare, start, step)


def batched_functions(plant: plants.Plant, controller: controllers.Controller, ctrl_axes: Any = None) -> EpisodeFunctions:
    """:func:`episode_functions` with ``start`` and ``step`` vmapped over lanes (episodes).

    ``ctrl_axes`` is a pytree prefix of the controller params: 0 for a leaf with one
    entry per lane (how conditions that share a program differ), None for a shared one.
    The plant params, its constants and the goal are shared; the carry, the noise, the
    disturbances and the keys are per lane.
    """
    fns = episode_functions(plant, controller)
    return EpisodeFunctions(
        prepare=fns.prepare,
        start=jax.vmap(fns.start, in_axes=(None, ctrl_axes, 0)),
        step=jax.vmap(fns.step, in_axes=(None, None, ctrl_axes, None, 0, 0, 0, 0)),
    )


def scan_steps(fns: EpisodeFunctions, pp, constants, cp, goal: Goal, carry: Carry, noise: Array, w, keys,
               tally: Callable | None = None, acc: Any = None, extra: Callable | None = None,
               last: Callable | None = None):
    """Run the steps of (a batch of) episodes: ``noise`` (steps, ...) holds the noise of
    readings 2..T+1, ``w`` and ``keys`` the per-step disturbances and keys (or None).
    With ``tally``, ``acc = tally(acc, step)`` is carried along (per-episode totals); with
    ``extra``, ``extra(step)`` is recorded beside each step. Returns ``(carry, acc, steps)``
    with the Step fields (and ``(Step, extra)`` with ``extra``) stacked over time first.

    With ``last`` only ``extra(step)`` is stacked over time (what a long batch must not
    write out at every step is left out) and ``last(step)`` of the final step is returned
    too: ``(carry, acc, extras, last)``."""

    def body(c, xs):
        episode, a, kept = c
        episode, out = fns.step(pp, constants, cp, goal, episode, *xs)
        a = a if tally is None else tally(a, out)
        if last is not None:
            return (episode, a, last(out)), extra(out)
        return (episode, a, kept), out if extra is None else (out, extra(out))

    if last is None:
        (carry, acc, _), steps = jax.lax.scan(body, (carry, acc, None), (noise, w, keys))
        return carry, acc, steps
    shapes = jax.eval_shape(lambda c: last(fns.step(pp, constants, cp, goal, c, noise[0],
                                                     None if w is None else w[0],
                                                     None if keys is None else keys[0])[1]), carry)
    start = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    (carry, acc, final), steps = jax.lax.scan(body, (carry, acc, start), (noise, w, keys))
    return carry, acc, steps, final


# --------------------------------------------------------------------------- noise


def draw_noise_traced(seed: Array, episode_ids: Array, steps: int, n_outputs: int) -> Array:
    """Standard-normal observation noise (len(ids), steps + 1, outputs) in float64, episode e
    from ``fold_in(key(seed), e)``: the traceable form of :func:`episode_noise`."""
    root = jax.random.key(seed)
    draw = lambda e: jax.random.normal(jax.random.fold_in(root, e), (steps + 1, n_outputs), jnp.float64)  # noqa: E731
    return jax.vmap(draw)(episode_ids)


def draw_disturbances_traced(seed: Array, episode_ids: Array, steps: int, n: int) -> Array:
    """Standard-normal process noise (len(ids), steps, n), episode e from
    ``fold_in(fold_in(key(seed), e), DISTURBANCE_STREAM)``."""
    root = jax.random.key(seed)

    def draw(e):
        return jax.random.normal(jax.random.fold_in(jax.random.fold_in(root, e), DISTURBANCE_STREAM), (steps, n),
                                 jnp.float64)

    return jax.vmap(draw)(episode_ids)


def controller_keys_traced(seed: Array, episode_ids: Array, steps: int) -> Array:
    """PRNG keys (len(ids), steps): step k of episode e gets
    ``fold_in(fold_in(fold_in(key(seed), e), CONTROLLER_STREAM), k)``."""
    root = jax.random.key(seed)

    def keys(e):
        base = jax.random.fold_in(jax.random.fold_in(root, e), CONTROLLER_STREAM)
        return jax.vmap(lambda k: jax.random.fold_in(base, k))(jnp.arange(steps, dtype=jnp.uint32))

    return jax.vmap(keys)(episode_ids)


draw_noise = jax.jit(draw_noise_traced, static_argnames=("steps", "n_outputs"))
_draw_disturbances = jax.jit(draw_disturbances_traced, static_argnames=("steps", "n"))


def episode_noise(seed: int, episode_ids, steps: int, n_agents: int, dtype="float64") -> Array:
    """Standard-normal observation noise (len(ids), steps + 1, outputs) of the given episodes.

    Drawn in float64 from ``fold_in(key(seed), e)`` and then cast, so float32 runs see
    the same noise as float64 runs, rounded.
    """
    ids = jnp.asarray(np.asarray(episode_ids, dtype=np.uint32))
    return draw_noise(jnp.uint32(seed), ids, steps, n_agents).astype(dtype)


def episode_disturbances(seed: int, episode_ids, steps: int, n: int, dtype="float64") -> Array:
    """Standard-normal process noise (len(ids), steps, n) of the given episodes (see :func:`episode_noise`)."""
    ids = jnp.asarray(np.asarray(episode_ids, dtype=np.uint32))
    return _draw_disturbances(jnp.uint32(seed), ids, steps, n).astype(dtype)


# --------------------------------------------------------------------------- batches of episodes

# XLA on the CPU compiles very small batches (seen: fewer than 8) into different
# code, whose round-off differs in the last bit. Padding every batch to a multiple
# of 8 makes an episode's result independent of how many run beside it, to the bit.
BATCH_MULTIPLE = 8


def padded(n: int, multiple: int = BATCH_MULTIPLE) -> int:
    return -(-max(n, 1) // multiple) * multiple


_BATCH_PROGRAMS: dict = {}


def batch_program(plant: plants.Plant, controller: controllers.Controller) -> Callable:
    """``jit(batch)(plant_params, ctrl_params, goal, noise, w, keys) -> Step`` of many episodes,
    one scan over time of a vmapped step, the Step fields (episodes, steps, ...).

    Compiled once per plant and controller layout: controllers of the same name and
    layout have the same code, so the first one's functions serve them all.
    """
    key = (plant.static, controller.name, controller.layout)
    if key not in _BATCH_PROGRAMS:
        fns = batched_functions(plant, controller)

        def batch(pp, cp, goal, noise, w, keys):
            constants = fns.prepare(pp)
            lanes = lambda a: None if a is None else jnp.moveaxis(a, 1, 0)  # noqa: E731
            _, _, steps = scan_steps(fns, pp, constants, cp, goal, fns.start(pp, cp, noise[:, 0]),
                                     lanes(noise[:, 1:]), lanes(w), lanes(keys))
            return jax.tree.map(lambda f: jnp.moveaxis(f, 0, 1), steps)

        _BATCH_PROGRAMS[key] = jax.jit(batch)
    return _BATCH_PROGRAMS[key]


def goal_of(cfg, dtype) -> Goal:
    return Goal(mean=jnp.asarray(cfg.agent.goal_mean, dtype), var=jnp.asarray(cfg.agent.goal_var, dtype))


def rollout_condition(cfg, name: str, noise, disturbances=None) -> dict[str, np.ndarray]:
    """Run ``noise.shape[0]`` episodes of the condition ``name`` of ``cfg`` on the given noise.

    Args:
      cfg: an :class:`carx_jax.config.ExperimentConfig` (``cfg.episodes`` is ignored here).
      name: one of ``cfg.conditions``.
      noise: standard-normal observation noise, (episodes, steps + 1, outputs); row 0 is the
        first reading's.
      disturbances: standard-normal process noise (episodes, steps, n) when the plant has any
        (see :func:`episode_disturbances`).

    Returns:
      ``{field: (episodes, steps, width)}`` for ``y``, ``u``, ``z``, ``goal_nll`` and the
      controller's ``info`` fields.
    """
    from carx_jax.config import check

    check(cfg)
    dtype = jnp.dtype(cfg.dtype)
    plant = plants.build(cfg.plant, dtype)
    controller = controllers.build(cfg.condition(name).controller, cfg.settings(name), cfg.context(name))
    expected = (cfg.steps + 1, plant.signals.n_outputs)
    shape = tuple(np.shape(noise))
    if len(shape) != 3 or shape[1:] != expected:
        raise ValueError(
            f"noise has shape {shape}: must be (episodes, steps + 1, agents) = (E, {expected[0]}, {expected[1]})"
        )
    n = shape[0]
    n_w = plant.signals.disturbances
    if n_w and disturbances is None:
        raise ValueError(f"plant.process_noise_var > 0: pass disturbances of shape ({n}, {cfg.steps}, {n_w})")
    if n_w and tuple(np.shape(disturbances)) != (n, cfg.steps, n_w):
        raise ValueError(f"disturbances have shape {np.shape(disturbances)}: must be ({n}, {cfg.steps}, {n_w})")
    size = padded(n)
    pad = lambda a: a if size == n else jnp.concatenate([a, jnp.broadcast_to(a[-1:], (size - n,) + a.shape[1:])])  # noqa: E731
    noise = pad(jnp.asarray(noise, dtype))
    w = pad(jnp.asarray(disturbances, dtype)) if n_w else None
    keys = None
    if controller.uses_key:
        raise ValueError(f"rollout_condition: the {controller.name} controller draws keys; use carx_jax.montecarlo.run")
    steps = batch_program(plant, controller)(plant.params, controller.params, goal_of(cfg, dtype), noise, w, keys)
    out = {"y": steps.y, "u": steps.u, "z": steps.z, "goal_nll": steps.goal_nll, **steps.info._asdict()}
    return {k: np.asarray(v[:n]) for k, v in out.items()}


def rollout(cfg, noise) -> Trajectory:
    """The paper's agents (``cfg.agent``, coupled or not) on the given noise, as a Trajectory.

    Args:
      cfg: an :class:`carx_jax.config.ExperimentConfig`; its ``agent`` section is run
        (``cfg.conditions`` is ignored; see :func:`rollout_condition` for any condition).
      noise: standard-normal draws, (episodes, steps + 1, agents); row 0 is the first reading's.

    Returns:
      Trajectory with fields shaped (episodes, steps, agents).
    """
    return _trajectory(rollout_condition(_paper_agent(cfg), "agent", noise))


@functools.lru_cache(maxsize=32)
def _paper_condition(coupled: bool):
    from carx_jax.conditions import ConditionConfig

    return ConditionConfig(name="agent", controller="arx_efe", settings={"coupled": coupled})


def _paper_agent(cfg):
    import dataclasses

    stats = dataclasses.replace(cfg.stats, reference=None)
    return dataclasses.replace(cfg, conditions=(_paper_condition(cfg.agent.coupled),), stats=stats)


def _trajectory(fields: dict[str, np.ndarray]) -> Trajectory:
    return Trajectory(**{f: jnp.asarray(fields[f]) for f in Trajectory._fields})


def simulate(cfg) -> Trajectory:
    """All ``cfg.episodes`` episodes of the paper's agents (``cfg.agent``), noise drawn from ``cfg.seed``.

    The episodes run in chunks of ``cfg.chunk_episodes`` through one compiled shape
    (the last chunk padded); the result is the same, to the bit, for any chunk size.
    Every trajectory is returned: for large runs use :func:`carx_jax.montecarlo.run`,
    which keeps per-episode summaries and only a few trajectories.
    """
    size = min(_paper_agent(cfg).chunk_episodes, cfg.episodes)
    parts = []
    for lo in range(0, cfg.episodes, size):
        ids = np.minimum(np.arange(lo, lo + size), cfg.episodes - 1)  # the last chunk repeats its last id
        traj = rollout(cfg, episode_noise(cfg.seed, ids, cfg.steps, cfg.n_agents, cfg.dtype))
        parts.append(Trajectory(*(f[: min(size, cfg.episodes - lo)] for f in traj)))
    if len(parts) == 1:
        return parts[0]
    return Trajectory(*(jnp.concatenate([getattr(p, f) for p in parts]) for f in Trajectory._fields))
