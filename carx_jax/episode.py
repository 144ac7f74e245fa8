"""One episode as a pure function of its noise, run under ``lax.scan``, batched by ``vmap``.

Step k = 1..T of an episode, for every agent i at once (the issue's order):

  1. y_k is the reading (y_1 from the initial state);
  2. x = regressor of the memories *before* y_k enters them;
  3. score y_k: surprise under the belief before the update, goal NLL;
  4. Normal-Gamma update with (x, y_k);
  5. y_k enters the output memory; choose u_k by grid search over x(u) and
     record the one-step prediction of y_{k+1};

then the plant runs with the clamped controls and y_{k+1} is read with
``noise[k]`` (row 0 is the first reading's noise).

Episode e's noise is drawn from ``fold_in(key(seed), e)``: a result never
depends on how many episodes run together, and two conditions run with the same
seed see the same noise (common random numbers).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import agent
from carx_jax.agent import belief, memory
from carx_jax.plants import get_plant
from carx_jax.types import Array, Trajectory


class PlantStatic(NamedTuple):
    """The plant settings that decide code, not numbers."""

    name: str
    integrator: str
    substeps: int


class EpisodeSpec(NamedTuple):
    """Everything static about an episode: one compiled function per distinct spec."""

    plant: PlantStatic
    agent: agent.AgentSpec
    steps: int
    dtype: str


class EpisodeParams(NamedTuple):
    """Everything traced: plant constants and agent numbers (a sweep may vmap these).

    ``log_norm[k]`` is ln Gamma(alpha_k + 1/2) - ln Gamma(alpha_k) with alpha_k = alpha0 + k/2,
    the filter's alpha when scoring reading k + 1 (the same in every episode; a host
    table keeps the surprise free of XLA's lgamma round-off).

    ``features`` (agents, D) bool, or None for all: the regressor slots an agent
    uses; the others are set to exactly 0. With False on the other agents' output
    slots, the coupled layout runs uncoupled agents (see :func:`layout_spec`).
    """

    plant: Any
    agent: agent.AgentParams
    log_norm: Any = None  # (steps,) Student-t normaliser of the surprise at each step
    features: Any = None


class Carry(NamedTuple):
    state: Array  # plant state
    y: Array  # (agents,) reading y_k, not yet scored
    beliefs: belief.NormalGamma  # stacked over agents
    mem: memory.Memory


def make_spec(cfg) -> EpisodeSpec:
    p = cfg.plant
    return EpisodeSpec(
        plant=PlantStatic(name=p.name, integrator=p.integrator, substeps=p.substeps),
        agent=agent.make_spec(cfg),
        steps=cfg.steps,
        dtype=cfg.dtype,
    )


def make_params(cfg) -> EpisodeParams:
    dtype = jnp.dtype(cfg.dtype)
    plant = get_plant(cfg.plant)
    log_norm = [belief.student_t_log_norm(cfg.agent.alpha0 + 0.5 * k) for k in range(cfg.steps)]
    return EpisodeParams(
        plant=plant.make_params(cfg.plant, dtype),
        agent=agent.make_params(cfg, dtype),
        log_norm=jnp.asarray(np.asarray(log_norm), dtype=dtype),
    )


def layout_spec(spec: EpisodeSpec) -> EpisodeSpec:
    """The spec of the program that runs ``spec``: always the coupled regressor layout.

    An uncoupled agent runs as a coupled one whose other-agent slots are held at
    exactly 0 (:func:`features`): their coefficients keep the prior (mean 0,
    precision untouched, since the rank-one updates keep exact zeros) and every
    other number is the uncoupled model's. So every condition of a run is one
    program, compiled once, and a condition gives the same bits run alone or beside
    the others.
    """
    mem = spec.agent.memory
    return spec._replace(agent=spec.agent._replace(memory=mem._replace(coupled=True)))


def features(spec: EpisodeSpec) -> np.ndarray:
    """(agents, D) bool mask over :func:`layout_spec`'s regressor: the slots ``spec`` uses."""
    own = layout_spec(spec).agent.memory.own_features()
    return np.ones_like(own) if spec.agent.memory.coupled else own


class EpisodeFunctions(NamedTuple):
    """One episode as three pure functions (see :func:`episode_functions`)."""

    prepare: Callable[[EpisodeParams], Any]  # params -> per-step plant constants
    start: Callable[[EpisodeParams, Array], Carry]  # (params, noise[0]) -> carry before step 1
    step: Callable[[EpisodeParams, Any, Carry, Array, Array], tuple[Carry, Trajectory]]  # one agent step


def episode_functions(spec: EpisodeSpec) -> EpisodeFunctions:
    """The episode of ``spec`` split into ``prepare``, ``start`` and ``step``.

    ``step(params, prepared, carry, noise_next, log_norm)`` runs steps 1-5 of the
    module docstring and the plant, and reads the next output with ``noise_next``;
    ``log_norm`` is this step's entry of ``params.log_norm``.
    """
    plant = get_plant(spec.plant)
    mspec = spec.agent.memory

    def prepare(params: EpisodeParams):
        return plant.discretize(params.plant)  # hoisted out of the time loop

    def start(params: EpisodeParams, noise0: Array) -> Carry:
        pp = params.plant
        state0 = plant.init(pp)
        return Carry(
            state=state0,
            y=plant.observe(pp, state0, noise0),
            beliefs=agent.init(spec.agent, params.agent),
            mem=memory.init(mspec, noise0.dtype),
        )

    def step(
        params: EpisodeParams, step_params, carry: Carry, noise_next: Array, log_norm: Array
    ) -> tuple[Carry, Trajectory]:
        pp, ap = params.plant, params.agent
        zeros = jnp.zeros_like(carry.y)

        def regressors(mem: memory.Memory) -> Array:
            x = memory.regressors(mspec, mem)
            return x if params.features is None else jnp.where(params.features, x, jnp.zeros_like(x))

        y = carry.y
        x = regressors(carry.mem)
        beliefs, surprise = agent.update(carry.beliefs, x, y, log_norm)
        goal_nll = belief.gaussian_nll(y, ap.goal_mean, ap.goal_var)
        yhist = memory.push(carry.mem.yhist, y)
        x0 = regressors(memory.Memory(yhist, memory.push(carry.mem.uhist, zeros)))
        u, info = agent.act(spec.agent, ap, beliefs, x0)
        state = plant.step(step_params, carry.state, u)
        out = Trajectory(
            y=y,
            u=u,
            z=plant.observe(pp, state, zeros),
            pred_mean=info.pred_mean,
            pred_var=info.pred_var,
            surprise=surprise,
            goal_nll=goal_nll,
        )
        nxt = Carry(
            state=state,
            y=plant.observe(pp, state, noise_next),
            beliefs=beliefs,
            mem=memory.Memory(yhist, memory.push(carry.mem.uhist, u)),
        )
        return nxt, out

    return EpisodeFunctions(prepare, start, step)


def make_episode(spec: EpisodeSpec) -> Callable[[EpisodeParams, Array], Trajectory]:
    """Pure function ``episode(params, noise) -> Trajectory`` of one episode.

    ``noise`` is (steps + 1, agents) standard-normal; the result's fields are (steps, agents).
    """
    fns = episode_functions(spec)

    def episode(params: EpisodeParams, noise: Array) -> Trajectory:
        prepared = fns.prepare(params)
        body = lambda carry, xs: fns.step(params, prepared, carry, *xs)  # noqa: E731
        return jax.lax.scan(body, fns.start(params, noise[0]), (noise[1:], params.log_norm))[1]

    return episode


def make_batch(spec: EpisodeSpec, per_episode_features: bool = False) -> Callable[[EpisodeParams, Array], Trajectory]:
    """``batch(params, noise) -> Trajectory`` of many episodes: one scan over time of a vmapped step.

    The same numbers as ``vmap(make_episode(spec))`` (the same operations per element),
    traced once per step rather than re-batched through the scan, which halves the
    time spent tracing. ``noise`` is (episodes, steps + 1, agents) and the result's
    fields are (episodes, steps, agents). With ``per_episode_features``,
    ``params.features`` is (episodes, agents, D): each episode its own regressor mask
    (how the conditions of a run share one batch).
    """
    fns = batched_functions(spec, per_episode_features)

    def batch(params: EpisodeParams, noise: Array) -> Trajectory:
        prepared = fns.prepare(params)
        body = lambda carry, xs: fns.step(params, prepared, carry, *xs)  # noqa: E731
        xs = (jnp.moveaxis(noise[:, 1:], 1, 0), params.log_norm)
        _, traj = jax.lax.scan(body, fns.start(params, noise[:, 0]), xs)
        return jax.tree.map(lambda f: jnp.moveaxis(f, 0, 1), traj)  # (episodes, steps, agents)

    return batch


def batched_functions(spec: EpisodeSpec, per_episode_features: bool = False) -> EpisodeFunctions:
    """:func:`episode_functions` with ``start`` and ``step`` vmapped over episodes.

    ``start(params, noise0)`` takes (episodes, agents) noise; ``step`` a carry and
    noise batched over episodes, with this step's ``log_norm`` shared. The params are
    shared, except ``features`` with ``per_episode_features`` ((episodes, agents, D)).
    """
    fns = episode_functions(spec)
    axes = EpisodeParams(plant=None, agent=None, log_norm=None, features=0 if per_episode_features else None)
    return EpisodeFunctions(
        prepare=fns.prepare,
        start=jax.vmap(fns.start, in_axes=(axes, 0)),
        step=jax.vmap(fns.step, in_axes=(axes, None, 0, 0, None)),
    )


# XLA on the CPU compiles very small batches (seen: fewer than 8) into different
# code, whose round-off differs in the last bit. Padding every batch to a multiple
# of 8 makes an episode's result independent of how many run beside it, to the bit.
BATCH_MULTIPLE = 8


@functools.lru_cache(maxsize=64)
def batched_episodes(spec: EpisodeSpec) -> Callable[[EpisodeParams, Array], Trajectory]:
    """The jitted batch function of a layout spec, per-episode features (compiled once per shape)."""
    return jax.jit(make_batch(spec, per_episode_features=True))


def draw_noise_traced(seed: Array, episode_ids: Array, steps: int, n_agents: int) -> Array:
    """Standard-normal noise (len(ids), steps + 1, agents) in float64, episode e from
    ``fold_in(key(seed), e)``: the traceable form of :func:`episode_noise`."""
    root = jax.random.key(seed)
    draw = lambda e: jax.random.normal(jax.random.fold_in(root, e), (steps + 1, n_agents), jnp.float64)  # noqa: E731
    return jax.vmap(draw)(episode_ids)


draw_noise = jax.jit(draw_noise_traced, static_argnames=("steps", "n_agents"))


def episode_noise(seed: int, episode_ids, steps: int, n_agents: int, dtype="float64") -> Array:
    """Standard-normal observation noise (len(ids), steps + 1, agents) of the given episodes.

    Drawn in float64 from ``fold_in(key(seed), e)`` and then cast, so float32 runs see
    the same noise as float64 runs, rounded.
    """
    ids = jnp.asarray(np.asarray(episode_ids, dtype=np.uint32))
    return draw_noise(jnp.uint32(seed), ids, steps, n_agents).astype(dtype)


def rollout(cfg, noise) -> Trajectory:
    """Run ``noise.shape[0]`` episodes of ``cfg`` on the given noise.

    Args:
      cfg: an :class:`carx_jax.config.ExperimentConfig` (``cfg.episodes`` is ignored here).
      noise: standard-normal draws, (episodes, steps + 1, agents); row 0 is the first reading's.

    Returns:
      Trajectory with fields shaped (episodes, steps, agents).
    """
    expected = (cfg.steps + 1, cfg.n_agents)
    shape = tuple(np.shape(noise))
    if len(shape) != 3 or shape[1:] != expected:
        raise ValueError(
            f"noise has shape {shape}: must be (episodes, steps + 1, agents) = (E, {expected[0]}, {expected[1]})"
        )
    spec = make_spec(cfg)
    noise = jnp.asarray(noise, dtype=cfg.dtype)
    n = shape[0]
    padded = -(-max(n, 1) // BATCH_MULTIPLE) * BATCH_MULTIPLE
    if padded != n:  # repeat the last episode's noise; the extra rows are dropped
        noise = jnp.concatenate([noise, jnp.broadcast_to(noise[-1:], (padded - n,) + expected)])
    mask = features(spec)
    params = make_params(cfg)._replace(features=jnp.asarray(np.broadcast_to(mask, (padded,) + mask.shape)))
    traj = batched_episodes(layout_spec(spec))(params, noise)
    return traj if padded == n else Trajectory(*(f[:n] for f in traj))


def simulate(cfg) -> Trajectory:
    """All ``cfg.episodes`` episodes with noise drawn from ``cfg.seed`` (see :func:`episode_noise`).

    The episodes run in chunks of ``cfg.mc.chunk_size`` through one compiled shape
    (the last chunk padded); the result is the same, to the bit, for any chunk size.
    Every trajectory is returned: for large runs use :func:`carx_jax.montecarlo.run`,
    which keeps per-episode summaries and only a few trajectories.
    """
    size = min(cfg.mc.chunk_size, cfg.episodes)
    parts = []
    for lo in range(0, cfg.episodes, size):
        ids = np.minimum(np.arange(lo, lo + size), cfg.episodes - 1)  # the last chunk repeats its last id
        traj = rollout(cfg, episode_noise(cfg.seed, ids, cfg.steps, cfg.n_agents, cfg.dtype))
        parts.append(Trajectory(*(f[: min(size, cfg.episodes - lo)] for f in traj)))
    if len(parts) == 1:
        return parts[0]
    return Trajectory(*(jnp.concatenate([getattr(p, f) for p in parts]) for f in Trajectory._fields))
