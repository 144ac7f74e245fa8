"""The ``carx-jax`` command: a Hydra app over :func:`carx_jax.experiment.run`.

Hydra composes ``configs/config.yaml`` with the command-line overrides; we turn
the result into frozen dataclasses (validated, before anything compiles) and
write every file under Hydra's output folder.

Bad input:

* a single run (and ``mc.vectorize_sweep=true``, every job of its sweep) is
  validated before Hydra starts, so a bad value is one line on stderr naming the
  field, the value and what is allowed, exit status 2, and no output folder at all;
* in a multirun (``-m``) a job with a bad value fails alone: it writes
  ``error.json`` (the message, field, value, allowed and its overrides) in its job
  folder and no result files, the other jobs run, and at the end the command names
  every failed job and exits with status 1. ``carx-jax-report`` lists them.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import pathlib
import sys
import time

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

import carx_jax  # noqa: F401  (enables float64 before any array exists)
from carx_jax import experiment
from carx_jax.checks import ConfigError
from carx_jax.compose import compose_config, from_omegaconf, register_defaults, register_resolvers
from carx_jax.conditions import config_dir

log = logging.getLogger("carx_jax")

#: What a failed multirun job leaves in its folder instead of results (carx-jax-report reads it).
ERROR_FILE = "error.json"

# Single run: what main() validated before Hydra started, reused by the task (same process).
_preflight_jobs: dict[tuple[str, ...], list] = {}


def _task(dcfg: DictConfig) -> None:
    from hydra.types import RunMode

    experiment.prepare_process()  # a job a launcher started elsewhere counts its own cores
    hc = HydraConfig.get()
    if hc.mode == RunMode.MULTIRUN:
        _sweep_job(dcfg, hc)
        return
    try:
        cfg = from_omegaconf(OmegaConf.to_container(dcfg, resolve=True))
    except ConfigError as err:
        _error(err)
        sys.exit(2)
    try:
        _run(cfg, hc)
    except (experiment.RunFolderError, ValueError) as err:
        _error(err)
        sys.exit(2)
    except KeyboardInterrupt:
        outdir = hc.runtime.output_dir
        print(
            f"carx-jax: interrupted; the completed chunks are saved in {outdir}. "
            f"Run the same command with hydra.run.dir={outdir} to continue.",
            file=sys.stderr,
        )
        sys.exit(130)


def _error(err: BaseException | str) -> None:
    print(f"carx-jax: error: {err}", file=sys.stderr)


def _run(cfg, hc) -> None:
    # JAX logs its backend probing (TPU, CUDA...) at INFO; Hydra shows INFO by default.
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
    outdir = hc.runtime.output_dir
    log.info("carx-jax %s: %d episodes x %s, output %s", carx_jax.__version__, cfg.episodes,
             ", ".join(cfg.condition_names), outdir)
    cache = experiment.compile_cache(cfg.mc.compile_cache)
    if cache:
        log.info("JAX compilation cache: %s", cache)
    if cfg.mc.vectorize_sweep:
        jobs = _vectorized_jobs(_sweep_params(hc), list(hc.overrides.task), list(hc.overrides.hydra))
        log.info("mc.vectorize_sweep: %d sweep values in one compiled run", len(jobs))
        dirs = [os.path.join(outdir, str(k)) for k in range(len(jobs))]
        for d, (overrides, _, composed) in zip(dirs, jobs):
            _write_job_config(d, overrides, composed)
        experiment.run_sweep([c for _, c, _ in jobs], dirs)
    else:
        experiment.run(cfg, outdir)


# --------------------------------------------------------------------------- multirun jobs


def _sweep_job(dcfg: DictConfig, hc) -> None:
    """One job of a multirun: a failure is recorded in the job folder and the sweep goes on."""
    outdir = pathlib.Path(hc.runtime.output_dir)
    overrides = list(hc.overrides.task)
    label = f"job {hc.job.num} ({' '.join(overrides)})"
    (outdir / ERROR_FILE).unlink(missing_ok=True)  # an earlier attempt's record; this attempt decides
    try:
        cfg = from_omegaconf(OmegaConf.to_container(dcfg, resolve=True))
        if cfg.mc.vectorize_sweep:
            raise ValueError("mc.vectorize_sweep = True: runs a sweep inside one job; start it without -m/--multirun")
        _run(cfg, hc)
    except KeyboardInterrupt:
        raise
    except Exception as err:  # noqa: BLE001 - every failure is recorded; the other jobs still run
        expected = isinstance(err, (ConfigError, experiment.RunFolderError, ValueError))
        record = {"status": "failed", "job": hc.job.num, "overrides": overrides, "type": type(err).__name__,
                  "error": _one_line(err)}
        if isinstance(err, ConfigError):
            record.update(field=err.field, value=_jsonable(err.value), allowed=err.allowed)
        _write_error(outdir, record)
        if expected:
            _error(f"{label}: {record['error']}")
        else:  # a bug, not bad input: keep the traceback (job log and stderr)
            log.exception("%s failed", label)
        log.error("%s failed; wrote %s (the other jobs go on)", label, outdir / ERROR_FILE)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _jsonable(value):
    try:
        json.dumps(value, allow_nan=False)
        return value
    except (TypeError, ValueError):
        return repr(value)


def _write_error(outdir: pathlib.Path, record: dict) -> None:
    from carx_jax import io

    io.write_json(outdir / ERROR_FILE, record)


class SweepFailures(Callback):
    """Hydra callback (added by :func:`main` to multiruns): names the failed jobs at the end.

    It runs in the process that started the sweep, whatever the launcher, and reads
    the ``error.json`` files this sweep's jobs wrote; with any, the command exits 1.
    """

    def __init__(self) -> None:
        super().__init__()
        self.t0 = time.time()

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        self.t0 = time.time()

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        sweep_dir = pathlib.Path(str(config.hydra.sweep.dir))
        failed = []
        for path in sorted(list(sweep_dir.glob(f"*/{ERROR_FILE}")) + list(sweep_dir.glob(f"*/*/{ERROR_FILE}"))):
            try:
                if path.stat().st_mtime < self.t0 - 1:
                    continue  # left by an earlier sweep in the same folder
                record = json.loads(path.read_text())
            except (OSError, ValueError):
                record = {}
            job = path.parent.relative_to(sweep_dir).as_posix()
            failed.append(f"  job {job} ({' '.join(record.get('overrides', []))}): {record.get('error', '?')}")
        if failed:
            n = len(failed)
            _error(
                f"{n} job{'s' if n > 1 else ''} of the sweep failed (each wrote {ERROR_FILE}; the other jobs "
                f"completed; carx-jax-report {sweep_dir} lists them):"
            )
            print("\n".join(failed), file=sys.stderr)
            sys.exit(1)


# --------------------------------------------------------------------------- vectorized sweeps


def _sweep_params(hc) -> dict:
    return dict(hc.sweeper.params or {})


def _vectorized_jobs(params: dict, task: list[str], hydra_overrides: list[str] = ()) -> list[tuple]:
    """The sweep's jobs (the cartesian product of ``hydra.sweeper.params``), composed and validated:
    (overrides, config, composed YAML text) per job.

    Raises ConfigError or ValueError naming the first bad job; nothing has run then.
    """
    key = tuple(task) + tuple(f"{k}={v}" for k, v in params.items())
    if key in _preflight_jobs:
        return _preflight_jobs[key]
    from hydra.core.override_parser.overrides_parser import OverridesParser

    if not params:
        raise ValueError("mc.vectorize_sweep = True: needs a sweep, e.g. +sweep=noise (hydra.sweeper.params is empty)")
    parser = OverridesParser.create()
    axes = []
    for name, value in params.items():
        override = parser.parse_overrides([f"{name}={value}"])[0]
        values = (list(override.sweep_string_iterator()) if override.is_sweep_override()
                  else [override.get_value_element_as_str()])
        axes.append([f"{name}={v}" for v in values])
    # hydra.* overrides (e.g. hydra.searchpath) are needed to compose, not part of a job's overrides
    extra = [o for o in hydra_overrides if o.lstrip("+~").startswith("hydra")]
    jobs = []
    for k, combo in enumerate(itertools.product(*axes)):
        try:
            composed = compose_config(extra + task + list(combo))
            cfg = from_omegaconf(OmegaConf.to_container(composed, resolve=True))
            jobs.append((task + list(combo), cfg, OmegaConf.to_yaml(composed, resolve=True)))
        except ConfigError as err:
            raise ValueError(
                f"mc.vectorize_sweep: sweep job {k} ({' '.join(combo)}): {err}; nothing was run (fix the value, "
                "or run the sweep with -m, where a bad job fails alone)"
            ) from None
    experiment.check_sweep([c for _, c, _ in jobs])
    _preflight_jobs[key] = jobs
    return jobs


def _write_job_config(job_dir: str, overrides: list[str], composed: str) -> None:
    """The job's overrides and composed config where Hydra puts them, so that carx-jax-report
    reads this folder like a multirun's."""
    from carx_jax import io

    with io.atomic_path(os.path.join(job_dir, ".hydra", "overrides.yaml")) as tmp:
        tmp.write_text(OmegaConf.to_yaml(OmegaConf.create(list(overrides))))
    with io.atomic_path(os.path.join(job_dir, ".hydra", "config.yaml")) as tmp:
        tmp.write_text(composed)


# --------------------------------------------------------------------------- before Hydra starts


def _preflight(argv: list[str]) -> str | None:
    """Validate a single run's config before Hydra creates its output folder.

    Returns the error line, or None when the config is valid or this is not a plain
    run (multirun, --cfg, --help...: Hydra handles those, and the task validates).
    """
    from hydra._internal.utils import get_args_parser

    try:
        args = get_args_parser().parse_args(argv)
    except SystemExit:  # Hydra prints its own usage error
        return None
    if args.multirun:
        vec = [o for o in args.overrides if o.split("=", 1)[0].lstrip("+") == "mc.vectorize_sweep"]
        if vec and vec[-1].split("=", 1)[-1].strip().lower() == "true":
            return "mc.vectorize_sweep = True: runs a sweep inside one job; start it without -m/--multirun"
        return None
    if (args.cfg or args.help or args.hydra_help or args.info or args.shell_completion or args.config_path
            or args.config_name or args.config_dir or args.experimental_rerun or args.resolve or args.package):
        return None
    try:
        composed = compose_config(args.overrides, with_hydra=True)
        container = OmegaConf.to_container(composed, resolve=False)
        container.pop("hydra", None)
        cfg = from_omegaconf(OmegaConf.to_container(OmegaConf.create(container), resolve=True))
        run_dir = _resolved_run_dir(composed)
        if cfg.mc.vectorize_sweep:
            params = {k: v for k, v in (OmegaConf.to_container(composed.hydra.sweeper.params or {}) or {}).items()}
            task = [o for o in args.overrides if not o.lstrip("+~").startswith("hydra")]
            hydra_ov = [o for o in args.overrides if o.lstrip("+~").startswith("hydra")]
            jobs = _vectorized_jobs(params, task, hydra_ov)
            folders = [(run_dir / str(k), c) for k, (_, c, _) in enumerate(jobs)] if run_dir else []
        else:
            folders = [(run_dir, cfg)] if run_dir else []
        for folder, c in folders:  # refuse a folder of another config before Hydra rewrites its .hydra/
            busy = experiment.check_folder(folder, c)
            if busy:
                return busy
        if not cfg.mc.vectorize_sweep:
            experiment.check_chunk(cfg)  # a chunk that cannot fit in memory, before Hydra makes a folder
        if run_dir is not None:
            try:  # Hydra would fail on it with its own message; the config is valid, so the folder is wanted
                run_dir.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                return f"hydra.run.dir = {str(run_dir)!r}: cannot create the output folder ({err.strerror or err})"
    except (ConfigError, experiment.RunFolderError, ValueError) as err:
        return str(err)
    except Exception:  # noqa: BLE001 - e.g. an interpolation only Hydra's app resolves: the task validates
        log.debug("pre-flight check skipped", exc_info=True)
    return None


def _resolved_run_dir(composed) -> pathlib.Path | None:
    try:
        return pathlib.Path(str(composed.hydra.run.dir))
    except Exception:  # noqa: BLE001 - an unresolvable run dir: Hydra itself will say so
        return None


def _app_function():
    return hydra.main(config_path=config_dir(), config_name="config", version_base=None)(_task)


_app = _app_function()


def main() -> None:
    """Console-script entry point."""
    experiment.prepare_process()
    register_resolvers()
    try:
        register_defaults()  # imports the plants and controllers, CARX_JAX_PLUGINS among them
    except ImportError as err:
        _error(err)
        sys.exit(2)
    argv = sys.argv[1:]
    problem = _preflight(argv)
    if problem is not None:
        _error(problem)
        sys.exit(2)
    if "-m" in argv or "--multirun" in argv:
        # name the failed jobs at the end, whatever the launcher (the callback runs in this process)
        sys.argv.append("+hydra.callbacks.carx_jax_sweep_failures._target_=carx_jax.cli.SweepFailures")
    _app()


if __name__ == "__main__":
    main()
