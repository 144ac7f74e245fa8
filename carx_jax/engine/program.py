"""The compiled programs that run a chunk: the plant constants, the noise, and one time scan per group.

* ``prepare(plant params) -> constants``: once per run;
* ``noise(seed, ids) -> Noise``: episode e's observation noise from
  ``fold_in(key(seed), e)`` (and its disturbances and controller keys, when the
  plant or a controller needs them), time-major;
* ``runs[g](plant params, constants, controller params, goal, noise, settle_tol,
  n_real) -> ChunkOutput``: every condition of group g on every episode, side by
  side (lane e * C + c), one scan over time that also keeps each episode's
  :class:`~carx_jax.engine.tally.Tally` and records each step's per-step fields;
* ``folds[g](acc, records, valid) -> acc``: those records added to the run's
  per-step sums in episode order, on the device
  (:func:`~carx_jax.engine.tally.fold_steps`).

A group's run compiles with its controller's ``compile_options`` on a CPU
(:func:`compile_run`). Separate programs compile side by side (:func:`compile_programs`); nothing but
the episode ids crosses to the device. With ``jobs > 0`` (a vectorised sweep)
every input but the noise carries a leading axis of that many sweep values.
"""

from __future__ import annotations

import concurrent.futures
import logging
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import plants
from carx_jax.engine import tally as tl
from carx_jax.engine.groups import Group, per_lane
from carx_jax.episode import (Goal, Step, batched_functions, controller_keys_traced, draw_disturbances_traced,
                              draw_noise_traced, scan_steps)


class Noise(NamedTuple):
    obs: Any  # (steps + 1, episodes, outputs)
    w: Any = None  # (steps, episodes, disturbances), or None
    keys: Any = None  # (steps, episodes) PRNG keys, or None


class ChunkOutput(NamedTuple):
    """What a group's program sends back, per lane (lane e * C + c: episode e under condition c)."""

    tally: tl.Tally  # (lanes, ...)
    final_z: Any  # (lanes, outputs) true outputs after the last step
    final_u: Any  # (lanes, inputs) the last controls
    records: Any  # (steps, lanes, W): each step's per-step fields (for the fold, which squares them too)
    valid: Any  # (lanes,) bool: a real episode that stayed finite
    kept: Step  # (steps, keep lanes, ...): the first lanes' trajectories (the episodes a chunk may keep)


class Programs(NamedTuple):
    prepare: Any
    noise: Any
    runs: tuple
    folds: tuple


def _noise_fn(steps: int, n_out: int, n_w: int, keys: bool, dtype):
    def noise(seed, ids):
        obs = jnp.moveaxis(draw_noise_traced(seed, ids, steps, n_out), 1, 0).astype(dtype)
        w = jnp.moveaxis(draw_disturbances_traced(seed, ids, steps, n_w), 1, 0).astype(dtype) if n_w else None
        k = jnp.moveaxis(controller_keys_traced(seed, ids, steps), 1, 0) if keys else None
        return Noise(obs, w, k)

    return noise


def _run_fn(plant: plants.Plant, group: Group, steps: int, keep: int, mesh=None):
    fns = batched_functions(plant, group.controller, group.axes)
    fields = tl.step_fields(group.controller.summary_fields)
    sig = plant.signals
    summary = group.controller.summary_fields
    n_cond = group.size
    tally_step = jax.vmap(lambda t, out, g, tol: tl.tally_step(t, out, g, tol, summary), in_axes=(0, 0, None, None))

    def run(pp, constants, cp, goal: Goal, noise: Noise, settle_tol, n_real):
        episodes = noise.obs.shape[1]
        lanes = lambda a: None if a is None else jnp.repeat(a, n_cond, axis=1)  # noqa: E731
        obs, w, keys = lanes(noise.obs), lanes(noise.w), lanes(noise.keys)
        cp = per_lane(cp, group.stacked, episodes)
        carry = fns.start(pp, cp, obs[0])
        lanes_n = episodes * n_cond
        start = tl.tally_start(lanes_n, sig.n_outputs, sig.n_inputs, group.info, summary, obs.dtype)
        # Only what is needed leaves the scan at every step: the records and the lanes a chunk may keep
        # (the first ones); the last true outputs and controls are carried.
        kept_lanes = lambda o: jax.tree.map(lambda a: a[:keep * n_cond], o)  # noqa: E731
        _, tallies, (records, kept), (z_last, u_last) = scan_steps(
            fns, pp, constants, cp, goal, carry, obs[1:], w, keys,
            lambda t, o: tally_step(t, o, goal.mean, settle_tol), start,
            extra=lambda o: (tl.record(o, fields), kept_lanes(o)), last=lambda o: (o.z, o.u))
        episode = jnp.arange(lanes_n) // n_cond
        valid = (episode < n_real) & tallies.finite
        return ChunkOutput(tallies, z_last, u_last, records, valid, kept)

    def fold(acc, records, valid):
        return tl.fold_steps(acc, records, valid, n_cond, mesh=mesh)

    return run, fold


def program_functions(plant: plants.Plant, groups: list[Group], steps: int, dtype: str, keep: int, jobs: int,
                      n_devices: int) -> Programs:
    """The jitted (not yet compiled) programs of a run; see the module docstring."""
    sig = plant.signals
    uses_key = any(g.controller.uses_key for g in groups)
    prepare = plant.prepare
    mesh = jax.sharding.Mesh(np.asarray(jax.local_devices()[:n_devices]), ("episodes",)) if n_devices > 1 else None
    shard = lambda *axes: jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(*axes))  # noqa: E731
    runs, folds = zip(*[_run_fn(plant, g, steps, keep, mesh=mesh) for g in groups])
    noise = _noise_fn(steps, sig.n_outputs, sig.disturbances, uses_key, dtype)
    if jobs:
        prepare = jax.vmap(prepare)
        runs = [jax.vmap(r, in_axes=(0, 0, 0, 0, None, 0, None)) for r in runs]
        folds = [jax.vmap(f) for f in folds]
    if n_devices == 1:
        return Programs(jax.jit(prepare), jax.jit(noise), tuple(jax.jit(r) for r in runs),
                        tuple(jax.jit(f) for f in folds))
    lead = [None] * (1 if jobs else 0)
    lane = shard(*lead, "episodes")
    steps_lane = shard(*lead, None, "episodes")
    out = ChunkOutput(tally=lane, final_z=lane, final_u=lane, records=steps_lane, valid=lane, kept=shard())
    return Programs(
        prepare=jax.jit(prepare, out_shardings=shard()),  # replicated
        noise=jax.jit(noise, out_shardings=shard(None, "episodes")),
        runs=tuple(jax.jit(r, out_shardings=out) for r in runs),
        folds=tuple(jax.jit(f, out_shardings=shard()) for f in folds),
    )


log = logging.getLogger("carx_jax.montecarlo")
_UNKNOWN_OPTIONS: set = set()  # compile options the installed XLA refused (warned once each)


def compile_run(lowered, options: tuple, platform: str):
    """A group's lowered run compiled with its controller's ``compile_options`` where ``platform`` is
    ``cpu`` (the options are XLA's CPU code generation; another platform compiles as it would).

    An option the installed XLA does not know (XLA renames and retires its flags between versions)
    is dropped with one warning: the program then computes the same with XLA's default code, which
    may differ at round-off and be slower. Other errors are raised."""
    wanted = {k: v for k, v in options if k not in _UNKNOWN_OPTIONS} if platform == "cpu" else {}
    while wanted:
        try:
            return lowered.compile(wanted)
        except Exception as err:  # noqa: BLE001 - jaxlib's error type has moved between versions
            refused = [k for k in wanted if f"'{k}'" in str(err) and "No such compile option" in str(err)]
            if not refused:
                raise
            for k in refused:
                _UNKNOWN_OPTIONS.add(k)
                del wanted[k]
                log.warning("this XLA has no compile option %r (jax %s): the program compiles without it, "
                            "with the same arithmetic in XLA's default code (results may differ at round-off)",
                            k, jax.__version__)
    return lowered.compile()


_COMPILED: dict = {}  # the most recent compiled programs, oldest first
_KEEP_COMPILED = 16


def compile_programs(plant: plants.Plant, groups: list[Group], steps: int, dtype: str, keep: int, jobs: int,
                     n_devices: int, batch: int, inputs: tuple) -> Programs:
    """The programs of :func:`program_functions` compiled for chunks of ``batch`` episodes.

    ``inputs`` = (plant params, goal, settle_tol, [accumulator per group]) as the run will
    pass them. ``prepare`` and ``noise`` compile in a background thread while the runs are
    traced (tracing is Python on one core, XLA compiles on all of them), and each run
    compiles as soon as it is traced. The noise compiles at XLA's default optimisation level:
    0.3 s more than at level 1 (hidden behind the paper agent's scan, which compiles at the
    same time, but not behind a cheap controller's), and 20% faster at every chunk (measured
    2026-12-18: `lqg`, 20 000 episodes, 0.205-0.208 s against 0.212-0.227 s); the bits are the
    same at every level (tested against :func:`carx_jax.episode.episode_noise`). The last few
    compiled programs are kept, so a process that alternates between configs does not recompile.
    """
    pp, goal, tol, accs = inputs
    shapes = tuple((np.shape(a), str(jnp.asarray(a).dtype)) for a in jax.tree.leaves((pp, goal, tol, accs,
                                                                                         [g.params for g in groups])))
    key = (plant.static, tuple(g.key for g in groups), steps, dtype, keep, jobs, n_devices, batch, shapes)
    if key not in _COMPILED:
        prog = program_functions(plant, groups, steps, dtype, keep, jobs, n_devices)
        seed = jax.ShapeDtypeStruct((), jnp.uint32)
        ids = jax.ShapeDtypeStruct((batch,), jnp.uint32)
        n_real = jax.ShapeDtypeStruct((), jnp.int32)
        platform = jax.local_devices()[0].platform
        with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
            prepare_low = prog.prepare.lower(pp)
            prepare = pool.submit(prepare_low.compile)
            noise_low = prog.noise.lower(seed, ids)
            noise = pool.submit(noise_low.compile)
            runs, folds = [], []
            for g, run, fold, acc in zip(groups, prog.runs, prog.folds, accs):
                low = run.lower(pp, prepare_low.out_info, g.params, goal, noise_low.out_info, tol, n_real)
                out = low.out_info
                folds.append(pool.submit(fold.lower(acc, out.records, out.valid).compile))
                job = (low, g.controller.compile_options, platform)
                runs.append(compile_run(*job) if len(groups) == 1 else pool.submit(compile_run, *job))
            runs = [r if not isinstance(r, concurrent.futures.Future) else r.result() for r in runs]
            _COMPILED[key] = Programs(prepare.result(), noise.result(), tuple(runs), tuple(f.result() for f in folds))
        while len(_COMPILED) > _KEEP_COMPILED:
            _COMPILED.pop(next(iter(_COMPILED)))
    return _COMPILED[key]


class Resident(NamedTuple):
    """A run's unchanging inputs, already where the compiled programs read them."""

    plant_params: Any
    constants: Any
    group_params: tuple
    goal: Any
    settle_tol: Any
    n_real: dict  # episodes in a chunk -> that count as a placed int32 scalar
    seed: Any  # the run's seed, for the noise program
    ids_sharding: Any  # how the noise program takes the episode ids (they change every chunk)


def resident_inputs(prog: Programs, plant_params, group_params: list, goal, settle_tol, counts, seed) -> Resident:
    """Place the inputs that every chunk passes unchanged (the plant's params, its constants, each
    group's params, the goal, the settling tolerance, the real-episode counts the chunks use, the seed)
    on the devices, with the shardings the compiled runs take them in, once per run.

    A compiled program given a host array, or an array on one device when it runs on several,
    copies it to its devices at every call: with many chunks of a cheap controller that copying
    was a sizeable share of a run (``lqg``: 20 parameter arrays per chunk). The values are the
    same, so are the results."""
    constants = prog.prepare(plant_params)
    shardings = prog.runs[0].input_shardings[0]
    noise_in = prog.noise.input_shardings[0]
    counts = sorted(int(n) for n in counts)
    trees = [plant_params, goal, settle_tol, [np.int32(n) for n in counts], np.uint32(seed), *group_params]
    specs = [shardings[0], shardings[3], shardings[5], [shardings[6]] * len(counts), noise_in[0],
             *(run.input_shardings[0][2] for run in prog.runs)]
    values, targets = [], []

    def mark(a, s):  # every leaf to place, in one device_put (one call instead of one per array)
        if s is None:
            return a
        values.append(a)
        targets.append(s)
        return _Slot(len(values) - 1)

    marked = [jax.tree.map(mark, t, sp, is_leaf=lambda x: x is None) for t, sp in zip(trees, specs)]
    placed = jax.device_put(values, targets)
    pp, gl, tol, n_real, sd, *params = [
        jax.tree.map(lambda x: placed[x.index] if isinstance(x, _Slot) else x, t, is_leaf=lambda x: isinstance(x, _Slot))
        for t in marked]
    return Resident(pp, constants, tuple(params), gl, tol, dict(zip(counts, n_real)), sd, noise_in[1])


class _Slot:
    """Where a leaf of :func:`resident_inputs` sits in its one ``device_put`` (a leaf, not a pytree)."""

    __slots__ = ("index",)

    def __init__(self, index: int):
        self.index = index


def compiled_programs() -> list[Programs]:
    """The compiled chunk programs held now, oldest first (for inspection: their HLO, their cost)."""
    return list(_COMPILED.values())


def clear_compiled() -> None:
    """Forget the compiled chunk programs: the next run compiles (or loads the cache) again."""
    _COMPILED.clear()


__all__ = ["ChunkOutput", "Noise", "Programs", "Resident", "clear_compiled", "compile_programs", "program_functions",
           "resident_inputs"]
