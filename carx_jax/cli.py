"""The ``carx-jax`` command: a Hydra app over :func:`carx_jax.experiment.run`.

Hydra composes ``configs/config.yaml`` with the command-line overrides; we turn
the result into frozen dataclasses (validated, before anything compiles) and
write every file under Hydra's output folder. A bad value is one line on stderr
naming the field, the value and what is allowed, with exit status 2.
"""

from __future__ import annotations

import itertools
import logging
import os
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

import carx_jax  # noqa: F401  (enables float64 before any array exists)
from carx_jax.config import ConfigError, config_dir, from_omegaconf, load_config, register_resolvers

log = logging.getLogger("carx_jax")


def _task(dcfg: DictConfig) -> None:
    try:
        cfg = from_omegaconf(OmegaConf.to_container(dcfg, resolve=True))
    except ConfigError as err:
        print(f"carx-jax: error: {err}", file=sys.stderr)
        sys.exit(2)
    from carx_jax import experiment

    # JAX logs its backend probing (TPU, CUDA...) at INFO; Hydra shows INFO by default.
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
    from carx_jax.montecarlo import RunFolderError, enable_compile_cache

    hc = HydraConfig.get()
    outdir = hc.runtime.output_dir
    log.info("carx-jax %s: %d episodes x %s, output %s", carx_jax.__version__, cfg.episodes, cfg.conditions, outdir)
    cache = enable_compile_cache(cfg.mc.compile_cache)
    if cache:
        log.info("JAX compilation cache: %s", cache)
    try:
        if cfg.mc.vectorize_sweep:
            jobs = _vectorized_jobs(hc)
            log.info("mc.vectorize_sweep: %d sweep values in one compiled run", len(jobs))
            dirs = [os.path.join(outdir, str(k)) for k in range(len(jobs))]
            for d, (overrides, _) in zip(dirs, jobs):
                _write_overrides(d, overrides)
            experiment.run_sweep([c for _, c in jobs], dirs)
        else:
            experiment.run(cfg, outdir)
    except (RunFolderError, ValueError) as err:
        print(f"carx-jax: error: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print(
            f"carx-jax: interrupted; the completed chunks are saved in {outdir}. "
            f"Run the same command with hydra.run.dir={outdir} to continue.",
            file=sys.stderr,
        )
        sys.exit(130)


def _vectorized_jobs(hc) -> list[tuple[list[str], "carx_jax.ExperimentConfig"]]:
    """The sweep's jobs (the cartesian product of ``hydra.sweeper.params``), composed and validated."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.types import RunMode

    if hc.mode == RunMode.MULTIRUN:
        raise ValueError("mc.vectorize_sweep = True: runs a sweep inside one job; start it without -m/--multirun")
    params = dict(hc.sweeper.params or {})
    if not params:
        raise ValueError("mc.vectorize_sweep = True: needs a sweep, e.g. +sweep=noise (hydra.sweeper.params is empty)")
    parser = OverridesParser.create()
    axes = []
    for key, value in params.items():
        override = parser.parse_overrides([f"{key}={value}"])[0]
        values = list(override.sweep_string_iterator()) if override.is_sweep_override() else [override.get_value_element_as_str()]
        axes.append([f"{key}={v}" for v in values])
    task = [o for o in hc.overrides.task]
    jobs = []
    for k, combo in enumerate(itertools.product(*axes)):
        try:
            jobs.append((task + list(combo), load_config(task + list(combo))))
        except ConfigError as err:
            raise ValueError(f"sweep job {k} ({' '.join(combo)}): {err}") from None
    return jobs


def _write_overrides(job_dir: str, overrides: list[str]) -> None:
    """The job's overrides where Hydra puts them, so that carx-jax-report reads this folder like a multirun."""
    from carx_jax import io

    with io.atomic_path(os.path.join(job_dir, ".hydra", "overrides.yaml")) as tmp:
        tmp.write_text(OmegaConf.to_yaml(OmegaConf.create(list(overrides))))


_app = hydra.main(config_path=config_dir(), config_name="config", version_base=None)(_task)


def main() -> None:
    """Console-script entry point."""
    register_resolvers()
    _app()


if __name__ == "__main__":
    main()
