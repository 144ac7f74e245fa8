"""The ``carx-jax`` command: a Hydra app over :func:`carx_jax.experiment.run`.

Hydra composes ``configs/config.yaml`` with the command-line overrides; we turn
the result into frozen dataclasses (validated, before anything compiles) and
write every file under Hydra's output folder. A bad value is one line on stderr
naming the field, the value and what is allowed, with exit status 2.
"""

from __future__ import annotations

import logging
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

import carx_jax  # noqa: F401  (enables float64 before any array exists)
from carx_jax.config import ConfigError, config_dir, from_omegaconf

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
    from carx_jax.montecarlo import RunFolderError

    outdir = HydraConfig.get().runtime.output_dir
    log.info("carx-jax %s: %d episodes x %s, output %s", carx_jax.__version__, cfg.episodes, cfg.conditions, outdir)
    try:
        experiment.run(cfg, outdir)
    except RunFolderError as err:
        print(f"carx-jax: error: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print(
            f"carx-jax: interrupted; the completed chunks are saved in {outdir}. "
            f"Run the same command with hydra.run.dir={outdir} to continue.",
            file=sys.stderr,
        )
        sys.exit(130)


_app = hydra.main(config_path=config_dir(), config_name="config", version_base=None)(_task)


def main() -> None:
    """Console-script entry point."""
    _app()


if __name__ == "__main__":
    main()
