"""Monte Carlo runs of any size: chunked, memory-bounded, resumable, sharded.

Episodes run in chunks of ``mc.chunk_size`` through one compiled function that
runs every condition on the same noise (the last chunk is padded to the same
shape). Of every episode we keep a per-episode
summary (:data:`EPISODE_FIELDS`), and per step the sums and sums of squares of
:data:`STEP_FIELDS` over finite episodes, accumulated *sequentially in episode
order* so that the result does not depend on the chunk size, to the bit. Full
trajectories are kept only for the first ``mc.keep_trajectories`` episodes.

With a run folder, every completed chunk is written atomically to
``chunks/chunk_<i>.npz`` (per condition: its summaries, its kept trajectories
and the accumulator state after it); running again on the same folder loads the
complete chunks and continues, and ends with the same numbers as an
uninterrupted run. A folder whose saved config (``mc_config.json``) differs from
the current one, in anything that changes results, is refused.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import json
import logging
import math
import os
import pathlib
import sys
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import io
from carx_jax.config import ExperimentConfig, to_dict
from carx_jax.episode import BATCH_MULTIPLE, EpisodeParams, EpisodeSpec, batched_functions, make_params, make_spec
from carx_jax.episode import draw_noise_traced, features, layout_spec
from carx_jax.types import Array, Trajectory

log = logging.getLogger(__name__)

EPISODE_FIELDS = ("mean_surprise", "mean_goal_nll", "final_position", "final_error", "final_control", "settle_step")
STEP_FIELDS = {"surprise": "surprise", "goal_nll": "goal_nll", "position": "z", "control": "u"}
# Config entries that do not change any number of a run (a resumed run may differ in them).
_NOT_IN_FINGERPRINT = {
    "output",
    ("mc", "progress"),
    ("mc", "log_every_s"),
    ("mc", "shard"),
    ("mc", "compile_cache"),
    ("mc", "vectorize_sweep"),
}


RunFolderError = io.RunFolderError  # the run folder cannot be used: mismatch, unreadable, busy, unwritable


class ConditionResult(NamedTuple):
    """Everything kept of one condition's episodes."""

    summaries: dict[str, np.ndarray]  # EPISODE_FIELDS -> (episodes, agents); "finite" -> (episodes,)
    per_step: dict[str, dict[str, np.ndarray]]  # STEP_FIELDS -> {"s1", "s2": (steps, agents), "n": (steps,)}
    kept: Trajectory  # (keep, steps, agents)
    seconds: float  # wall time of the chunks run now, all conditions together
    compile_seconds: float  # of which the first call (compilation and one chunk)


# --------------------------------------------------------------------------- per-episode summary


class Tally(NamedTuple):
    """Per-episode running totals, carried through the time scan beside the episode."""

    surprise: Array  # (agents,) sum over the steps so far, in order
    goal_nll: Array  # (agents,)
    inside: Array  # (agents,) int32: steps since the last one outside the settling band
    finite: Array  # () bool: every value recorded so far is finite


def tally_start(n_agents: int, dtype) -> Tally:
    zero = jnp.zeros((n_agents,), dtype)
    return Tally(zero, zero, jnp.zeros((n_agents,), jnp.int32), jnp.asarray(True))


def tally_step(tally: Tally, out: Trajectory, goal_mean: Array, settle_tol: Array) -> Tally:
    """Add one step of one episode: sums in step order (``0 + x_1 + x_2 + ...``), the run of
    steps inside the band at the end, and whether anything was not finite."""
    inside = jnp.abs(out.y - goal_mean) < settle_tol
    finite = tally.finite & jnp.all(jnp.stack([jnp.all(jnp.isfinite(f)) for f in out]))
    return Tally(
        surprise=tally.surprise + out.surprise,
        goal_nll=tally.goal_nll + out.goal_nll,
        inside=jnp.where(inside, tally.inside + 1, 0),
        finite=finite,
    )


def episode_summaries(tally: Tally, final_z, final_u, steps: int, goal_mean) -> dict[str, np.ndarray]:
    """Per-episode summaries (host) from the tallies and the last step's positions and controls.

    ``settle_step`` is the 1-based step k from which |y_j - m*| < tol for every j >= k
    (-1 when the last reading is outside the tolerance); ``finite`` is False when any
    recorded value is not finite (a diverged episode). Means are sum * (1/steps), in the
    run's dtype.
    """
    s = np.asarray(tally.surprise)
    dtype = s.dtype
    per_step = dtype.type(1) / dtype.type(steps)
    inside = np.asarray(tally.inside)
    z = np.array(final_z)
    with np.errstate(invalid="ignore", over="ignore"):
        return {
            "mean_surprise": s * per_step,
            "mean_goal_nll": np.asarray(tally.goal_nll) * per_step,
            "final_position": z,
            "final_error": np.abs(z - np.asarray(goal_mean, dtype)),
            "final_control": np.array(final_u),
            "settle_step": np.where(inside > 0, steps - inside + 1, -1).astype(np.int32),
            "finite": np.array(tally.finite),
        }


def shared_spec(specs: tuple[EpisodeSpec, ...]) -> EpisodeSpec:
    """The one program (:func:`carx_jax.episode.layout_spec`) that runs every condition."""
    union = layout_spec(specs[0])
    if any(layout_spec(s) != union for s in specs):
        raise ValueError(f"conditions differ in more than agent.coupled: {specs}")
    return union


def condition_params(specs: tuple[EpisodeSpec, ...], params: list[EpisodeParams]) -> EpisodeParams:
    """The chunk function's params: the first condition's, with a (conditions, agents, D)
    ``features`` mask (the conditions differ only in it)."""
    shared_spec(specs)
    return params[0]._replace(features=jnp.asarray(np.stack([features(s) for s in specs])))


class ChunkProgram(NamedTuple):
    """The three functions that run a chunk (see :func:`chunk_program`)."""

    prepare: Any  # params -> plant constants, once per run
    noise: Any  # (seed, ids) -> (steps + 1, episodes, agents) standard-normal noise
    run: Any  # (params, prepared, noise, settle_tol) -> ChunkOutput


class ChunkOutput(NamedTuple):
    """What a chunk sends back, per lane (lane e * C + c: episode e under condition c)."""

    steps: Array  # (lanes, len(STEP_FIELDS), steps, agents): the per-step fields, 0 in diverged episodes
    tally: Tally  # (lanes, ...)
    final_z: Array  # (lanes, agents) positions after the last step
    final_u: Array  # (lanes, agents) the last controls
    traj: Trajectory  # (steps, lanes, agents): the scan's own output, read only for kept episodes


def chunk_program(specs: tuple[EpisodeSpec, ...], n_devices: int, jobs: int = 0) -> ChunkProgram:
    """The jitted functions that run chunks of every condition of ``specs`` on common noise.

    * ``prepare(params)``: the plant's per-step constants (run once per run);
    * ``noise(seed, ids)``: episode e's noise from ``fold_in(key(seed), e)``, time-major;
    * ``run(params, prepared, noise, settle_tol)``: every condition of every episode,
      side by side, as one scan over time that also keeps each episode's :class:`Tally`;
      it returns a :class:`ChunkOutput` (the full trajectories stay on the device
      unless the chunk holds kept episodes).

    The conditions share one program (:func:`shared_spec`): lane ``e * C + c`` of the
    batch is episode e under condition c, with that condition's regressor mask
    (``params`` comes from :func:`condition_params`), so one compilation serves all
    conditions and a device's episodes stay on it under every condition. Three
    programs rather than one, so that they compile side by side
    (:func:`compile_program`); nothing but the episode ids crosses to the device. With
    ``jobs > 0`` the params and settle_tol carry a leading axis of that many sweep
    values (``mc.vectorize_sweep``), and so do the outputs; the noise is shared.
    """
    spec = shared_spec(specs)
    fns = batched_functions(spec, per_episode_features=True)
    tally = jax.vmap(tally_step, in_axes=(0, 0, None, None))
    steps, n_agents, dtype = spec.steps, spec.agent.memory.n_agents, spec.dtype
    n_cond = len(specs)

    def noise(seed, ids):
        return jnp.moveaxis(draw_noise_traced(seed, ids, steps, n_agents), 1, 0).astype(dtype)

    def run(params, prepared, noise, settle_tol):
        lanes = jnp.repeat(noise, n_cond, axis=1)  # lane e * C + c: episode e under condition c
        params = params._replace(features=jnp.tile(params.features, (noise.shape[1], 1, 1)))
        goal = params.agent.goal_mean

        def body(carry, xs):
            episode, acc = carry
            episode, out = fns.step(params, prepared, episode, *xs)
            return (episode, tally(acc, out, goal, settle_tol)), out

        acc = jax.vmap(lambda _: tally_start(n_agents, dtype))(lanes[0])
        (_, acc), traj = jax.lax.scan(body, (fns.start(params, lanes[0]), acc), (lanes[1:], params.log_norm))
        fields = jnp.stack([getattr(traj, attr) for attr in STEP_FIELDS.values()], axis=1)  # (steps, F, lanes, agents)
        fields = jnp.where(acc.finite[:, None, None, None], jnp.transpose(fields, (2, 1, 0, 3)), 0.0)
        return ChunkOutput(fields, acc, traj.z[-1], traj.u[-1], traj)

    if jobs:
        prepare, run = jax.vmap(fns.prepare), jax.vmap(run, in_axes=(0, 0, None, 0))
    else:
        prepare = fns.prepare
    if n_devices == 1:
        return ChunkProgram(jax.jit(prepare), jax.jit(noise), jax.jit(run))
    mesh = jax.sharding.Mesh(np.asarray(jax.local_devices()[:n_devices]), ("episodes",))
    shard = lambda *axes: jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(*axes))  # noqa: E731
    lead = [None] * (1 if jobs else 0)
    return ChunkProgram(
        prepare=jax.jit(prepare, out_shardings=shard()),  # replicated
        noise=jax.jit(noise, out_shardings=shard(None, "episodes")),
        run=jax.jit(run, out_shardings=ChunkOutput(*([shard(*lead, "episodes")] * 4), shard(*lead, None, "episodes"))),
    )


_COMPILED: dict = {}  # the most recent compiled programs, oldest first
_KEEP_COMPILED = 16


def compile_program(
    specs: tuple[EpisodeSpec, ...], n_devices: int, jobs: int, params: EpisodeParams, tol: Array, batch: int
) -> ChunkProgram:
    """:func:`chunk_program` compiled for chunks of ``batch`` episodes (kept for the process).

    ``prepare`` and ``noise`` compile in a background thread while ``run`` is traced:
    tracing is Python on one core, XLA compiles on all of them, so their compilation
    leaves the critical path. On the CPU the noise compiles at XLA's optimisation
    level 1: half the compile time, the same bits (tested against
    :func:`carx_jax.episode.episode_noise`), and its run time is negligible. The last
    few programs are kept, so a process that alternates between configs does not
    recompile.
    """
    shapes = tuple((a.shape, str(a.dtype)) for a in jax.tree.leaves((params, tol)))
    key = (specs, n_devices, jobs, batch, shapes)
    if key not in _COMPILED:
        prog = chunk_program(specs, n_devices, jobs)
        seed = jax.ShapeDtypeStruct((), jnp.uint32)
        ids = jax.ShapeDtypeStruct((batch,), jnp.uint32)
        with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
            prepare_low = prog.prepare.lower(params)
            prepare = pool.submit(prepare_low.compile)
            noise_low = prog.noise.lower(seed, ids)
            quick = {"xla_backend_optimization_level": 1} if jax.default_backend() == "cpu" else None
            noise = pool.submit(noise_low.compile, quick)
            run = prog.run.lower(params, prepare_low.out_info, noise_low.out_info, tol).compile()
            _COMPILED[key] = ChunkProgram(prepare.result(), noise.result(), run)
        while len(_COMPILED) > _KEEP_COMPILED:
            _COMPILED.pop(next(iter(_COMPILED)))
    return _COMPILED[key]


def clear_compiled() -> None:
    """Forget the compiled chunk programs: the next run compiles (or loads the cache) again."""
    _COMPILED.clear()


# --------------------------------------------------------------------------- per-step accumulation (host)


class StepAccumulator:
    """Per-step sums over finite episodes, added one episode at a time in episode order."""

    def __init__(self, steps: int, agents: int):
        self.s1 = {f: np.zeros((steps, agents)) for f in STEP_FIELDS}
        self.s2 = {f: np.zeros((steps, agents)) for f in STEP_FIELDS}
        self.n = np.zeros((steps,), np.int64)

    @np.errstate(over="ignore")  # finite but huge values may still overflow s2: inf, not NaN
    def add(self, fields: np.ndarray, finite: np.ndarray) -> None:
        """Add episodes in order: ``fields`` (episodes, len(STEP_FIELDS), steps, agents),
        0 where an episode diverged (``finite`` False).

        The episodes go into one C-ordered buffer below a first row that holds the sums
        so far, and ``np.add.reduce`` down that outer axis adds them one after the other
        (NumPy sums pairwise only along the fast axis): the same additions in the same
        order whatever the chunking.
        """
        names = list(STEP_FIELDS)
        buf = np.empty((len(fields) + 1,) + fields.shape[1:])
        buf[1:] = fields
        for sums, square in ((self.s1, False), (self.s2, True)):
            if square:
                np.square(buf[1:], out=buf[1:])
            for k, name in enumerate(names):
                buf[0, k] = sums[name]
            total = np.add.reduce(buf, axis=0)
            for k, name in enumerate(names):
                sums[name] = total[k].copy()
        self.n = self.n + int(finite.sum())

    def state(self) -> dict[str, np.ndarray]:
        out = {"acc_n": self.n}
        for f in STEP_FIELDS:
            out[f"acc_s1_{f}"], out[f"acc_s2_{f}"] = self.s1[f], self.s2[f]
        return out

    def load(self, data) -> None:
        self.n = np.asarray(data["acc_n"])
        for f in STEP_FIELDS:
            self.s1[f], self.s2[f] = np.asarray(data[f"acc_s1_{f}"]), np.asarray(data[f"acc_s2_{f}"])

    def result(self) -> dict[str, dict[str, np.ndarray]]:
        return {f: {"s1": self.s1[f], "s2": self.s2[f], "n": self.n} for f in STEP_FIELDS}


# --------------------------------------------------------------------------- progress


class Progress:
    """A progress bar on a terminal, periodic log lines otherwise (``mc.progress``)."""

    def __init__(self, total: int, mode: str = "auto", every_s: float = 10.0, stream=None):
        self.total, self.every_s = total, every_s
        self.stream = stream if stream is not None else sys.stderr
        if mode == "auto":
            mode = "bar" if getattr(self.stream, "isatty", lambda: False)() else "log"
        self.mode = mode
        self.done, self.rate_done = 0, 0
        self.t0 = self.t_rate = self.t_last = time.perf_counter()

    def start_rate(self) -> None:
        """Count throughput from now on (after loading chunks and compiling)."""
        self.t_rate, self.rate_done = time.perf_counter(), self.done

    def update(self, n: int, label: str) -> None:
        self.done += n
        now = time.perf_counter()
        rate = (self.done - self.rate_done) / max(now - self.t_rate, 1e-9)
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        text = f"{label}: {self.done}/{self.total} episodes, {rate:,.0f} episodes/s, {left:,.1f} s left"
        if self.mode == "bar":
            width = 30
            fill = int(width * self.done / max(self.total, 1))
            self.stream.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {text}   ")
            if self.done >= self.total:
                self.stream.write("\n")
            self.stream.flush()
        elif self.mode == "log" and (now - self.t_last >= self.every_s or self.done >= self.total):
            log.info(text)
            self.t_last = now


# --------------------------------------------------------------------------- run folder


def fingerprint(cfg: ExperimentConfig) -> dict[str, Any]:
    """The part of a config that decides a run's numbers and its chunk files, and the
    engine version that computed them (chunks of another version are not mixed in)."""
    import carx_jax

    return {**_without(cfg, _NOT_IN_FINGERPRINT), "engine_version": carx_jax.__version__}


# ...and, beyond those, the ones that do not change any result file (summary.json holds the rest).
_EXECUTION_ONLY = _NOT_IN_FINGERPRINT | {("mc", "chunk_size")}


def _without(cfg: ExperimentConfig, keys) -> dict[str, Any]:
    data = to_dict(cfg)
    for key in keys:
        if isinstance(key, tuple):
            data[key[0]].pop(key[1], None)
        else:
            data.pop(key, None)
    return data


def result_config(cfg: ExperimentConfig) -> dict[str, Any]:
    """The config entries that decide a run's results (summary.json's ``config``).

    Chunk size, sharding, progress, caching and output choices are left out: they
    change how a run executes, never its numbers, so the same experiment gives the
    same summary.json bytes however it was run (they are in run_info.json).
    """
    return _without(cfg, _EXECUTION_ONLY)


def execution_config(cfg: ExperimentConfig) -> dict[str, Any]:
    """The entries :func:`result_config` leaves out."""
    full = to_dict(cfg)
    out: dict[str, Any] = {}
    for key in sorted(_EXECUTION_ONLY, key=str):
        if isinstance(key, tuple):
            out.setdefault(key[0], {})[key[1]] = full[key[0]][key[1]]
        else:
            out[key] = full[key]
    return out


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else k)
        return out
    return [] if a == b else [f"{prefix} (folder: {a!r}, now: {b!r})"]


def claim_folder(run_dir: pathlib.Path, cfg: ExperimentConfig) -> None:
    """Record the config in a new run folder, or check it against the recorded one."""
    path = run_dir / "mc_config.json"
    want = fingerprint(cfg)
    if path.exists():
        try:
            have = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise RunFolderError(f"{path} is unreadable ({err}); use a new folder") from None
        diff = _diff_keys(have, want)
        if diff:
            raise RunFolderError(
                f"{run_dir} holds a run with another config; refusing to mix results. Differs in: "
                + "; ".join(diff)
                + ". Use a new folder (hydra.run.dir=...) or the folder's settings."
            )
    else:
        io.write_json(path, want)


def _chunk_path(run_dir: pathlib.Path, index: int) -> pathlib.Path:
    return run_dir / "chunks" / f"chunk_{index:06d}.npz"


def _load_chunk(path: pathlib.Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError):
        log.warning("chunk file %s is unreadable; it will be run again", path)
        return None


def enable_compile_cache(setting: str) -> str | None:
    """Point JAX's persistent compilation cache at a folder (``mc.compile_cache``).

    A second run of the same shapes, in any process, then loads the compiled code
    instead of compiling it again (seconds saved per run). ``off`` leaves JAX alone.
    """
    if setting == "off":
        return None
    if setting == "auto":
        root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        setting = os.path.join(root, "carx-jax", "xla")
    try:
        os.makedirs(setting, exist_ok=True)
    except OSError as err:
        log.warning("compilation cache %s unusable (%s); compiling without it", setting, err)
        return None
    jax.config.update("jax_compilation_cache_dir", setting)
    return setting


# --------------------------------------------------------------------------- the chunk loop


def split_host_devices(environ=None) -> None:
    """One XLA host device per CPU core, unless ``XLA_FLAGS`` already sets a count.

    The Monte Carlo engine shards each chunk's episodes over all local devices
    (``mc.shard``); on a CPU this splits the work over the cores explicitly, which
    measured about 23% faster on 2 cores than XLA's own threading alone. Results do not
    depend on the device count, to the bit (tested). Must run before JAX starts its
    backend; set ``XLA_FLAGS=--xla_force_host_platform_device_count=1`` to opt out.
    """
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        count = max(os.cpu_count() or 1, 1)
        environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def padded_chunk(chunk_size: int, n_devices: int) -> int:
    """Compiled batch size: chunk_size rounded up to a multiple of 8 per device."""
    mult = BATCH_MULTIPLE * n_devices
    return -(-chunk_size // mult) * mult


def local_devices(cfg: ExperimentConfig) -> int:
    return jax.local_device_count() if cfg.mc.shard else 1


def run(cfg: ExperimentConfig, run_dir=None) -> dict[str, ConditionResult]:
    """All ``cfg.episodes`` episodes of every condition, chunk by chunk, on common noise.

    With ``run_dir`` every completed chunk is saved, and a second call on the same
    folder continues from the saved chunks (see the module docstring).
    """
    return run_jobs([cfg], [run_dir], vectorize=False)[0]


def vectorizable(cfgs: list[ExperimentConfig]) -> None:
    """Raise ValueError unless the configs differ only in traced numbers (one compiled function)."""
    first = cfgs[0]
    for i, cfg in enumerate(cfgs[1:], start=1):
        same = (
            [make_spec(cfg.with_condition(c)) for c in cfg.conditions]
            == [make_spec(first.with_condition(c)) for c in first.conditions]
            and (cfg.seed, cfg.episodes, cfg.conditions, cfg.mc.chunk_size, cfg.mc.keep_trajectories)
            == (first.seed, first.episodes, first.conditions, first.mc.chunk_size, first.mc.keep_trajectories)
            and cfg.plant.n_masses == first.plant.n_masses
        )
        if not same:
            diff = [k.split(" ")[0] for k in _diff_keys(fingerprint(first), fingerprint(cfg))]
            raise ValueError(
                f"mc.vectorize_sweep: job {i} differs from job 0 in {', '.join(diff)}, which changes the compiled "
                "function (shapes, branches or the episode layout); only numbers such as noise variance, eta, "
                "goals, masses, damping, stiffness, dt can share one. Run this sweep with -m instead."
            )


class _Job:
    """One job's accumulating results."""

    def __init__(self, cfg: ExperimentConfig, run_dir):
        self.cfg = cfg
        self.run_dir = pathlib.Path(run_dir) if run_dir is not None else None
        self.accs = {c: StepAccumulator(cfg.steps, cfg.n_agents) for c in cfg.conditions}
        self.parts: dict[str, list] = {c: [] for c in cfg.conditions}
        self.kept: dict[str, list] = {c: [] for c in cfg.conditions}

    def completed_chunks(self, n_chunks: int) -> int:
        """How many chunks, in order from the first, the folder holds complete."""
        if self.run_dir is None:
            return 0
        done = 0
        while done < n_chunks and _chunk_path(self.run_dir, done).exists():
            done += 1
        return done

    def read(self, index: int) -> dict[str, np.ndarray] | None:
        return _load_chunk(_chunk_path(self.run_dir, index))

    def apply(self, data: dict[str, np.ndarray]) -> None:
        """Take a saved chunk as if it had just been run."""
        for c in self.cfg.conditions:
            self.parts[c].append({k: data[f"{c}/{k}"] for k in (*EPISODE_FIELDS, "finite")})
            self.kept[c].append(Trajectory(*(data[f"{c}/kept_{f}"] for f in Trajectory._fields)))
            self.accs[c].load({k.split("/", 1)[1]: v for k, v in data.items() if k.startswith(f"{c}/acc_")})

    def add(self, index: int, lo: int, hi: int, keep: int, out: ChunkOutput) -> None:
        """Take chunk ``index`` (episodes [lo, hi)) from its lanes, lane e * C + c (see
        :func:`chunk_program`); ``out.traj`` is None when no episode of the chunk is kept."""
        record: dict[str, np.ndarray] = {"episodes": np.asarray([lo, hi])}
        n = hi - lo
        n_cond = len(self.cfg.conditions)
        for c, name in enumerate(self.cfg.conditions):
            own = lambda a, c=c: a[c::n_cond][:n]  # noqa: E731
            summ = episode_summaries(
                Tally(*map(own, out.tally)), own(out.final_z), own(out.final_u), self.cfg.steps, self.cfg.agent.goal_mean
            )
            self.accs[name].add(own(out.steps), summ["finite"])
            if out.traj is not None:
                n_keep = min(keep, hi) - lo
                kept_part = Trajectory(*(np.ascontiguousarray(np.moveaxis(f[:, c::n_cond][:, :n_keep], 0, 1)) for f in out.traj))
            else:
                empty = np.zeros((0, self.cfg.steps, self.cfg.n_agents), out.final_z.dtype)
                kept_part = Trajectory(*(empty,) * len(Trajectory._fields))
            self.parts[name].append(summ)
            self.kept[name].append(kept_part)
            record.update({f"{name}/{k}": v for k, v in summ.items()})
            record.update({f"{name}/kept_{f}": getattr(kept_part, f) for f in Trajectory._fields})
            record.update({f"{name}/{k}": v for k, v in self.accs[name].state().items()})
        if self.run_dir is not None:
            io.write_npz(_chunk_path(self.run_dir, index), record)

    def results(self, seconds: float, compile_seconds: float) -> dict[str, ConditionResult]:
        out = {}
        for c in self.cfg.conditions:
            summaries = {k: np.concatenate([p[k] for p in self.parts[c]]) for k in (*EPISODE_FIELDS, "finite")}
            kept = Trajectory(*(np.concatenate([getattr(k, f) for k in self.kept[c]]) for f in Trajectory._fields))
            out[c] = ConditionResult(summaries, self.accs[c].result(), kept, seconds, compile_seconds)
            log.info("%s: %d episodes, %d diverged", c, self.cfg.episodes, int((~summaries["finite"]).sum()))
        return out


def run_jobs(cfgs: list[ExperimentConfig], run_dirs=None, *, vectorize: bool = True) -> list[dict]:
    """Several configs that differ only in traced numbers, as one vmapped axis.

    ``mc.vectorize_sweep``: one compiled function runs every job's chunk at once
    (params stacked on a leading axis, the noise shared); each job gets the files
    and numbers it would get run alone, in its own folder of ``run_dirs``.

    Each run folder is locked for the call (a second process is refused, see
    :func:`carx_jax.io.folder_lock`); SIGINT and SIGTERM stop it between chunks,
    as KeyboardInterrupt, with every completed chunk file saved
    (:func:`carx_jax.io.stop_at_safe_points`).
    """
    run_dirs = list(run_dirs) if run_dirs is not None else [None] * len(cfgs)
    with contextlib.ExitStack() as stack:
        for d in run_dirs:
            if d is not None:
                stack.enter_context(io.folder_lock(d))
        stack.enter_context(io.stop_at_safe_points())
        return _run_jobs(cfgs, run_dirs, vectorize)


def _run_jobs(cfgs: list[ExperimentConfig], run_dirs: list, vectorize: bool) -> list[dict]:
    if vectorize:
        vectorizable(cfgs)
    cfg = cfgs[0]
    if cfg.dtype == "float32":
        log.warning(
            "dtype=float32: measured on the paper experiment (carx-jax-bench), float32 chooses other controls than "
            "float64 in every episode, from step 4 on, and moves summary means by 0.24, 0.18 and 0.11 nats at 90, "
            "1000 and 10000 steps, far outside their 95% CIs; no horizon makes it safe (README, "
            "Reliability): use float64 for results"
        )
    conditions = cfg.conditions
    specs = tuple(make_spec(cfg.with_condition(c)) for c in conditions)
    jobs = [_Job(c, d) for c, d in zip(cfgs, run_dirs)]
    for job in jobs:
        if job.run_dir is not None:
            claim_folder(job.run_dir, job.cfg)
            stale = io.remove_stale_temporaries(job.run_dir) + io.remove_stale_temporaries(job.run_dir / "chunks")
            if stale:
                log.info("removed %d partial file(s) an interrupted run left in %s", stale, job.run_dir)
    per_job = [condition_params(specs, [make_params(j.cfg.with_condition(c)) for c in conditions]) for j in jobs]
    tols = [jnp.asarray(j.cfg.stats.settle_tol, cfg.dtype) for j in jobs]
    if vectorize:
        params = jax.tree.map(lambda *xs: jnp.stack(xs), *per_job)
        tol = jnp.stack(tols)
    else:
        (params,), (tol,) = per_job, tols
    n_dev = local_devices(cfg)
    size, batch = cfg.mc.chunk_size, padded_chunk(cfg.mc.chunk_size, n_dev)
    n_chunks = math.ceil(cfg.episodes / size)
    keep = min(cfg.mc.keep_trajectories, cfg.episodes)
    seed = jnp.uint32(cfg.seed)
    progress = Progress(cfg.episodes, cfg.mc.progress, cfg.mc.log_every_s)
    label = " + ".join(conditions) + (f" x {len(jobs)} sweep values" if vectorize else "")

    saved = min(j.completed_chunks(n_chunks) for j in jobs)  # resume where every job has its chunks
    first = 0
    while first < saved:
        data = [j.read(first) for j in jobs]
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
    if first < n_chunks:
        prog = compile_program(specs, n_dev, len(jobs) if vectorize else 0, params, tol, batch)
        prepared = prog.prepare(params)
        io.check_stop()  # a signal during the compilation: stop before the first chunk

    def launch(index: int):
        """Start chunk ``index`` (JAX dispatches asynchronously: it runs while we store the previous one)."""
        lo = index * size
        ids = np.arange(lo, lo + batch)
        ids[min(size, cfg.episodes - lo) :] = min(lo + size, cfg.episodes) - 1  # pad with the last episode
        return prog.run(params, prepared, prog.noise(seed, jnp.asarray(ids, jnp.uint32)), tol)

    pending = launch(first) if first < n_chunks else None
    for index in range(first, n_chunks):
        lo, hi = index * size, min((index + 1) * size, cfg.episodes)
        # the full trajectories cross to the host only when the chunk holds kept episodes
        out = pending._replace(traj=pending.traj if lo < keep else None)
        out = jax.tree.map(np.asarray, out)
        if index == first:
            compile_seconds = time.perf_counter() - t0  # the first call compiles (or loads the cache)
            progress.start_rate()
        pending = launch(index + 1) if index + 1 < n_chunks else None
        for k, job in enumerate(jobs):
            job.add(index, lo, hi, keep, jax.tree.map(lambda a, k=k: a[k], out) if vectorize else out)
        progress.update(hi - lo, label)
        io.check_stop()  # between chunks: every completed chunk is on disk
    seconds = time.perf_counter() - t0
    log.info(
        "%d chunks run in %.2f s (first call, with compilation: %.2f s)", n_chunks - first, seconds, compile_seconds
    )
    return [j.results(seconds, compile_seconds) for j in jobs]
