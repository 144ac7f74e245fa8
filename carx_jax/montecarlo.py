"""Monte Carlo runs of any size: every condition on common noise, chunk by chunk.

Episodes run in chunks (at most ``mc.chunk_size``, never more than the episodes to
run) through compiled programs of one shape, the last chunk padded
(:mod:`carx_jax.engine.program`). Of every episode we keep a per-episode summary,
and per step the sums and sums of squares of the per-step fields over finite
episodes, added on the device in episode order, so that the result does not
depend on the chunk size, to the bit. Full trajectories are kept only for the
first ``mc.keep_trajectories`` episodes. With a run folder every completed chunk
is saved and a second run continues from them (:mod:`carx_jax.engine.runfolder`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import io, plants
from carx_jax.config import ExperimentConfig, check
from carx_jax.engine import budget, runfolder
from carx_jax.engine import tally as tl
from carx_jax.engine.groups import Group, make_groups
from carx_jax.engine.process import enable_compile_cache, local_devices, split_host_devices  # noqa: F401
from carx_jax.engine.program import ChunkOutput, clear_compiled, compile_programs  # noqa: F401
from carx_jax.engine.progress import Progress
from carx_jax.engine.runfolder import RunFolderError, fingerprint  # noqa: F401
from carx_jax.episode import Goal
from carx_jax.types import Trajectory

log = logging.getLogger(__name__)


class Fields(dict):
    """A dict of arrays whose entries also read as attributes (``kept.u`` is ``kept["u"]``)."""

    def __getattr__(self, name: str):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None

    def trajectory(self) -> Trajectory:
        """The paper agent's Trajectory of these fields (an ARX-EFE condition's)."""
        return Trajectory(**{f: self[f] for f in Trajectory._fields})


class ConditionResult(NamedTuple):
    """Everything kept of one condition's episodes."""

    controller: str
    summaries: dict[str, np.ndarray]  # metric -> (episodes, agents); "finite" -> (episodes,)
    per_step: dict[str, dict[str, np.ndarray]]  # field -> {"s1", "s2": (steps, width), "n": (steps,)}
    kept: Fields  # field -> (kept, steps, width)
    seconds: float  # wall time of the chunks run now, all conditions together
    compile_seconds: float  # of which the first call (compilation and one chunk)


def run(cfg: ExperimentConfig, run_dir=None) -> dict[str, ConditionResult]:
    """All ``cfg.episodes`` episodes of every condition, chunk by chunk, on common noise.

    With ``run_dir`` every completed chunk is saved, and a second call on the same
    folder continues from the saved chunks (the folder is locked for the call).
    """
    return run_jobs([cfg], [run_dir], vectorize=False)[0]


def run_jobs(cfgs: list[ExperimentConfig], run_dirs=None, *, vectorize: bool = True) -> list[dict]:
    """Several configs that differ only in traced numbers, as one vmapped axis (``mc.vectorize_sweep``).

    One compiled program per group runs every job's chunk at once (params stacked on a
    leading axis, the noise shared); each job gets the files and numbers it would get
    run alone, in its own folder of ``run_dirs``. The folders are taken with
    :func:`carx_jax.engine.runfolder.session` unless the caller holds them already.
    """
    run_dirs = list(run_dirs) if run_dirs is not None else [None] * len(cfgs)
    with runfolder.session(run_dirs):
        return run_in_session(cfgs, run_dirs, vectorize=vectorize)


def vectorizable(cfgs: list[ExperimentConfig]) -> None:
    """Raise ValueError unless the configs differ only in traced numbers (one compiled program)."""
    first = cfgs[0]
    plant0 = plants.build(first.plant, first.dtype)
    groups0 = [g.key for g in make_groups([first])]
    for i, cfg in enumerate(cfgs[1:], start=1):
        same = (
            plants.build(cfg.plant, cfg.dtype).static == plant0.static
            and [g.key for g in make_groups([cfg])] == groups0
            and (cfg.seed, cfg.episodes, cfg.steps, cfg.dtype, cfg.condition_names, cfg.mc.chunk_size,
                 cfg.mc.keep_trajectories)
            == (first.seed, first.episodes, first.steps, first.dtype, first.condition_names, first.mc.chunk_size,
                first.mc.keep_trajectories)
        )
        if not same:
            diff = [k.split(" ")[0] for k in runfolder.diff_keys(fingerprint(first), fingerprint(cfg))]
            raise ValueError(
                f"mc.vectorize_sweep: job {i} differs from job 0 in {', '.join(diff)}, which changes the compiled "
                "function (shapes, branches or the episode layout); only numbers such as noise variance, eta, "
                "goals, masses, damping, stiffness, dt can share one. Run this sweep with -m instead."
            )


FLOAT32_WARNING = (
    "dtype=float32: measured on the paper experiment (carx-jax-bench), float32 chooses other controls than "
    "float64 in every episode, from step 4 on, and moves summary means by 0.24, 0.18 and 0.11 nats at 90, "
    "1000 and 10000 steps, far outside their 95% CIs; no horizon makes it safe (docs/reliability.md): use "
    "float64 for results"
)


class _Job:
    """One job's accumulating results (host side)."""

    def __init__(self, cfg: ExperimentConfig, run_dir, groups: list[Group], keep: int):
        self.cfg, self.keep = cfg, keep
        self.run_dir = None if run_dir is None else run_dir
        self.groups = groups
        self.drives = cfg.signals.drives
        self.parts: dict[str, list] = {c: [] for c in cfg.condition_names}
        self.kept: dict[str, list] = {c: [] for c in cfg.condition_names}
        self.finite = {c: 0 for c in cfg.condition_names}
        self.acc: list[Any] = [None] * len(groups)  # per group: field -> (s1, s2), device or host

    def apply(self, data: dict[str, np.ndarray]) -> None:
        """Take a saved chunk as if it had just been run."""
        for k, g in enumerate(self.groups):
            for c in g.names:
                self.parts[c].append({key.split("/", 1)[1]: v for key, v in data.items()
                                      if key.startswith(f"{c}/") and not key.startswith((f"{c}/kept/", f"{c}/acc/"))})
                self.kept[c].append({key.rsplit("/", 1)[1]: v for key, v in data.items()
                                     if key.startswith(f"{c}/kept/")})
                self.finite[c] = int(data[f"{c}/acc/n"])
            self.acc[k] = {f: (np.stack([data[f"{c}/acc/s1/{f}"] for c in g.names]),
                               np.stack([data[f"{c}/acc/s2/{f}"] for c in g.names])) for f in self.acc[k]}

    def add(self, index: int, lo: int, hi: int, outs: list[ChunkOutput], kept_here: bool) -> None:
        """Take chunk ``index`` (episodes [lo, hi)) from each group's lanes, lane e * C + c."""
        record: dict[str, np.ndarray] = {"episodes": np.asarray([lo, hi])}
        n = hi - lo
        cfg = self.cfg
        for k, (g, out) in enumerate(zip(self.groups, outs)):
            self.acc[k] = out.acc
            host_acc = jax.tree.map(np.asarray, out.acc) if self.run_dir is not None else None
            for c, name in enumerate(g.names):
                own = lambda a, c=c, C=g.size: np.asarray(a)[c::C][:n]  # noqa: E731
                summ = tl.episode_summaries(tl.Tally(*jax.tree.map(own, tuple(out.tally))), own(out.final_z),
                                            own(out.final_u), cfg.steps, cfg.agent.goal_mean, self.drives,
                                            g.controller.summary_fields)
                self.finite[name] += int(summ["finite"].sum())
                kept = {}
                if kept_here:
                    n_keep = min(self.keep, hi) - lo
                    fields = _fields_of(out.kept)
                    kept = {f: np.ascontiguousarray(np.moveaxis(np.asarray(v)[:, c::g.size][:, :n_keep], 0, 1))
                            for f, v in fields.items()}
                self.parts[name].append(summ)
                self.kept[name].append(kept)
                record.update({f"{name}/{key}": v for key, v in summ.items()})
                record.update({f"{name}/kept/{f}": v for f, v in kept.items()})
                if host_acc is not None:
                    record[f"{name}/acc/n"] = np.asarray(self.finite[name])
                    for f, (s1, s2) in host_acc.items():
                        record[f"{name}/acc/s1/{f}"], record[f"{name}/acc/s2/{f}"] = s1[c], s2[c]
        if self.run_dir is not None:
            io.write_npz(runfolder.chunk_path(self.run_dir, index), record)

    def results(self, seconds: float, compile_seconds: float, empty_kept: dict) -> dict[str, ConditionResult]:
        out = {}
        steps = self.cfg.steps
        for k, g in enumerate(self.groups):
            acc = jax.tree.map(np.asarray, self.acc[k])
            for c, name in enumerate(g.names):
                summaries = {key: np.concatenate([p[key] for p in self.parts[name]]) for key in self.parts[name][0]}
                parts = [p for p in self.kept[name] if p]
                kept = Fields({f: np.concatenate([p[f] for p in parts]) if parts else empty_kept[k][f]
                               for f in empty_kept[k]})
                n = np.full((steps,), self.finite[name], np.int64)
                per_step = {f: {"s1": s1[c], "s2": s2[c], "n": n} for f, (s1, s2) in acc.items()}
                out[name] = ConditionResult(g.controller.name, summaries, per_step, kept, seconds, compile_seconds)
                log.info("%s: %d episodes, %d diverged", name, self.cfg.episodes, int((~summaries["finite"]).sum()))
        return {c: out[c] for c in self.cfg.condition_names}


def _fields_of(step) -> dict[str, Any]:
    return {"y": step.y, "u": step.u, "z": step.z, "goal_nll": step.goal_nll, **step.info._asdict()}


def run_in_session(cfgs: list[ExperimentConfig], run_dirs: list, *, vectorize: bool) -> list[dict]:
    """:func:`run_jobs` inside a :func:`~carx_jax.engine.runfolder.session` the caller holds."""
    for c in cfgs:
        check(c)
    if vectorize:
        vectorizable(cfgs)
    cfg = cfgs[0]
    if cfg.dtype == "float32":
        log.warning(FLOAT32_WARNING)
    for c, d in zip(cfgs, run_dirs):
        if d is not None:
            runfolder.prepare(d, c)
    dtype = jnp.dtype(cfg.dtype)
    jobs_n = len(cfgs) if vectorize else 0
    plant = plants.build(cfg.plant, dtype)
    groups = make_groups(cfgs if vectorize else [cfg])
    n_dev = local_devices(cfg.mc.shard)
    size, batch = budget.chunk_sizes(cfg.mc.chunk_size, cfg.episodes, n_dev)
    budget.check_fits(batch, jobs_n, plant, groups, cfg.steps, cfg.dtype, cfg.mc.chunk_size)
    n_chunks = math.ceil(cfg.episodes / size)
    keep = min(cfg.mc.keep_trajectories, cfg.episodes)
    keep_lanes = min(keep, batch)

    def stack(values):
        return jnp.stack(values) if vectorize else values[0]

    plant_params = jax.tree.map(lambda *xs: stack(list(xs)), *[plants.build(c.plant, dtype).params for c in cfgs]) \
        if vectorize else plant.params
    goal = Goal(mean=stack([jnp.asarray(c.agent.goal_mean, dtype) for c in cfgs]),
                var=stack([jnp.asarray(c.agent.goal_var, dtype) for c in cfgs]))
    tol = stack([jnp.asarray(c.stats.settle_tol, dtype) for c in cfgs])
    jobs = [_Job(c, d, groups, keep) for c, d in zip(cfgs, run_dirs)]

    sig = plant.signals
    widths = []
    for g in groups:
        shapes = dict.fromkeys(tl.step_fields(g.controller.summary_fields))
        info_shapes = _info_shapes(g, sig, cfg.dtype)
        for f in shapes:
            shapes[f] = sig.n_inputs if f == "control" else (sig.n_outputs if f in tl.BASE_STEP_FIELDS
                                                             else int(np.prod(info_shapes[f].shape)))
        widths.append(shapes)
    lead = (len(cfgs),) if vectorize else ()
    acc0 = [{f: (np.zeros(lead + (g.size, cfg.steps, w)), np.zeros(lead + (g.size, cfg.steps, w)))
             for f, w in wd.items()} for g, wd in zip(groups, widths)]
    for j in jobs:
        j.acc = [jax.tree.map(lambda a: a[0] if vectorize else a, a0) for a0 in acc0]
    empty_kept = [_empty_kept(g, sig, cfg.steps, cfg.dtype) for g in groups]

    progress = Progress(cfg.episodes, cfg.mc.progress, cfg.mc.log_every_s)
    label = " + ".join(cfg.condition_names) + (f" x {len(jobs)} sweep values" if vectorize else "")
    saved = min(runfolder.completed_chunks(j.run_dir, n_chunks) for j in jobs)  # resume where every job has its chunks
    first = 0
    while first < saved:
        data = [runfolder.load_chunk(runfolder.chunk_path(j.run_dir, first)) for j in jobs]
        if any(d is None for d in data):  # unreadable: run it (and what follows) again
            break
        for j, d in zip(jobs, data):
            j.apply(d)
        progress.update(min((first + 1) * size, cfg.episodes) - first * size, f"{label} (loaded)")
        first += 1
        io.check_stop()
    if first:
        log.info("loaded %d of %d chunks from the run folder", first, n_chunks)

    compile_seconds = 0.0
    t0 = time.perf_counter()
    acc = [jax.tree.map(lambda *xs: stack([jnp.asarray(x) for x in xs]), *[j.acc[k] for j in jobs])
           for k in range(len(groups))]
    if first < n_chunks:
        prog = compile_programs(plant, groups, cfg.steps, cfg.dtype, keep_lanes, jobs_n, n_dev, batch,
                                (plant_params, goal, tol, acc))
        constants = prog.prepare(plant_params)
        io.check_stop()  # a signal during the compilation: stop before the first chunk
    seed = jnp.uint32(cfg.seed)

    def launch(index: int, accs):
        """Start chunk ``index`` (JAX dispatches asynchronously: it runs while we store the previous one)."""
        lo = index * size
        ids = np.arange(lo, lo + batch)
        n_real = min(size, cfg.episodes - lo)
        ids[n_real:] = lo + n_real - 1  # pad with the last episode
        noise = prog.noise(seed, jnp.asarray(ids, jnp.uint32))
        return [run(plant_params, constants, g.params, goal, noise, tol, a, jnp.int32(n_real))
                for run, g, a in zip(prog.runs, groups, accs)]

    pending = launch(first, acc) if first < n_chunks else None
    for index in range(first, n_chunks):
        lo, hi = index * size, min((index + 1) * size, cfg.episodes)
        outs = pending
        kept_here = lo < keep
        host = [o._replace(kept=o.kept if kept_here else None, acc=None) for o in outs]
        host = jax.tree.map(np.asarray, host)
        host = [h._replace(acc=o.acc) for h, o in zip(host, outs)]
        if index == first:
            compile_seconds = time.perf_counter() - t0  # the first call compiles (or loads the cache)
            progress.start_rate()
        pending = launch(index + 1, [o.acc for o in outs]) if index + 1 < n_chunks else None
        for k, job in enumerate(jobs):
            mine = [jax.tree.map(lambda a, k=k: a[k], h) for h in host] if vectorize else host
            job.add(index, lo, hi, mine, kept_here)
        progress.update(hi - lo, label)
        io.check_stop()  # between chunks: every completed chunk is on disk
    progress.close()
    seconds = time.perf_counter() - t0
    log.info("%d chunks run in %.2f s (first call, with compilation: %.2f s)", n_chunks - first, seconds,
             compile_seconds)
    return [j.results(seconds, compile_seconds, empty_kept) for j in jobs]


def _info_shapes(g: Group, sig, dtype) -> dict:
    ctrl = g.controller
    y0 = jax.ShapeDtypeStruct((sig.n_outputs,), np.dtype(dtype))
    state = jax.eval_shape(ctrl.init, ctrl.params, y0)
    _, _, info = jax.eval_shape(ctrl.step, ctrl.params, state, y0, jax.random.key(0) if ctrl.uses_key else None)
    return info._asdict()


def _empty_kept(g: Group, sig, steps: int, dtype) -> dict:
    dt = np.dtype(dtype)
    out = {"y": np.zeros((0, steps, sig.n_outputs), dt), "u": np.zeros((0, steps, sig.n_inputs), dt),
           "z": np.zeros((0, steps, sig.n_outputs), dt), "goal_nll": np.zeros((0, steps, sig.n_outputs), dt)}
    for f, s in _info_shapes(g, sig, dtype).items():
        out[f] = np.zeros((0, steps) + tuple(s.shape), s.dtype)
    return out


__all__ = ["ConditionResult", "Fields", "RunFolderError", "fingerprint", "run", "run_in_session", "run_jobs",
           "vectorizable"]
