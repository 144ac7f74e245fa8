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

import logging
import time

import jax
import numpy as np

from carx_jax import io
from carx_jax.config import ExperimentConfig
from carx_jax.engine import program, runfolder
from carx_jax.engine.collect import ConditionResult, Fields, Job
from carx_jax.engine.plan import compile_plan, device_acc, make_plan, vectorizable
from carx_jax.engine.program import clear_compiled  # noqa: F401
from carx_jax.engine.progress import Progress
from carx_jax.engine.runfolder import RunFolderError, fingerprint  # noqa: F401

log = logging.getLogger(__name__)

FLOAT32_WARNING = (
    "dtype=float32: on the paper experiment float32 chooses other controls than float64 in every episode and "
    "moves summary means far outside their 95% CIs at 90, 1000 and 10000 steps (carx-jax-bench --only-drift; "
    "the figures are in docs/reliability.md): use float64 for results"
)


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
    run alone, in its own folder of ``run_dirs``.
    """
    run_dirs = list(run_dirs) if run_dirs is not None else [None] * len(cfgs)
    with runfolder.session(run_dirs):
        return run_in_session(cfgs, run_dirs, vectorize=vectorize)


def run_in_session(cfgs: list[ExperimentConfig], run_dirs: list, *, vectorize: bool) -> list[dict]:
    """:func:`run_jobs` inside a :func:`~carx_jax.engine.runfolder.session` the caller holds."""
    plan = make_plan(cfgs, vectorize)
    cfg = plan.cfg
    if cfg.dtype == "float32":
        log.warning(FLOAT32_WARNING)
    folders = [(c, d) for c, d in zip(cfgs, run_dirs) if d is not None]
    for c, d in folders:  # every folder checked before any is claimed
        runfolder.check(d, c)
    for c, d in folders:
        runfolder.prepare(d, c)
    jobs = [Job(c, d, plan) for c, d in zip(cfgs, run_dirs)]
    size, n_chunks = plan.size, plan.n_chunks
    progress = Progress(cfg.episodes, cfg.mc.progress, cfg.mc.log_every_s)
    label = " + ".join(cfg.condition_names) + (f" x {len(jobs)} sweep values" if plan.jobs else "")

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
    acc = device_acc(plan, [j.acc for j in jobs])
    if first < n_chunks:
        prog = compile_plan(plan, acc)
        counts = {min(size, cfg.episodes - k * size) for k in range(first, n_chunks)}
        fixed = program.resident_inputs(prog, plan.plant_params, [g.params for g in plan.groups], plan.goal,
                                        plan.tol, counts, cfg.seed)
        io.check_stop()  # a signal during the compilation: stop before the first chunk

    def launch(index: int, accs):
        """Start chunk ``index`` (JAX dispatches asynchronously: it runs while we store the previous one)."""
        lo = index * size
        ids = np.arange(lo, lo + plan.batch)
        n_real = min(size, cfg.episodes - lo)
        ids[n_real:] = lo + n_real - 1  # pad with the last episode
        noise = prog.noise(fixed.seed, jax.device_put(ids.astype(np.uint32), fixed.ids_sharding))
        outs = [run(fixed.plant_params, fixed.constants, cp, fixed.goal, noise, fixed.settle_tol, fixed.n_real[n_real])
                for run, cp in zip(prog.runs, fixed.group_params)]
        return [(o, fold(a, o.records, o.valid)) for o, fold, a in zip(outs, prog.folds, accs)]

    pending = launch(first, acc) if first < n_chunks else None
    for index in range(first, n_chunks):
        lo, hi = index * size, min((index + 1) * size, cfg.episodes)
        kept_here = lo < plan.keep
        outs, accs = [o for o, _ in pending], [a for _, a in pending]
        # the next chunk is queued before this one is read back, so the devices never wait for the host
        pending = launch(index + 1, accs) if index + 1 < n_chunks else None
        # the trajectories cross to the host only when the chunk holds kept episodes, and only those
        host = jax.tree.map(np.asarray, [o._replace(kept=None, records=None, valid=None) for o in outs])
        host = [(h._replace(kept=_kept_lanes(o.kept, plan, g.size) if kept_here else None), a)
                for h, o, g, a in zip(host, outs, plan.groups, accs)]
        if index == first:
            compile_seconds = time.perf_counter() - t0  # the first call compiles (or loads the cache)
        for k, job in enumerate(jobs):
            mine = [(jax.tree.map(lambda a, k=k: a[k], h), a[k]) for h, a in host] if plan.jobs else host
            job.add(index, lo, hi, mine, kept_here)
        progress.update(hi - lo, label)
        if index == first:  # the rate counts the chunks after the first (which compiled)
            progress.start_rate()
        io.check_stop()  # between chunks: every completed chunk is on disk
    progress.close()
    seconds = time.perf_counter() - t0
    log.info("%d chunks run in %.2f s (first call, with compilation: %.2f s)", n_chunks - first, seconds,
             compile_seconds)
    return [j.results(seconds, compile_seconds) for j in jobs]


def _kept_lanes(steps, plan, n_cond: int):
    """The first lanes' trajectories of a chunk (the episodes it keeps), on the host (the lanes
    axis follows time, and the sweep axis when vectorised)."""
    lanes = plan.keep_lanes * n_cond
    return jax.tree.map(lambda f: np.asarray(f)[:, :, :lanes] if plan.jobs else np.asarray(f)[:, :lanes], steps)


__all__ = ["ConditionResult", "Fields", "Progress", "RunFolderError", "fingerprint", "run", "run_in_session",
           "run_jobs", "vectorizable"]
