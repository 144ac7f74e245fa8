"""Tune the ``pid`` condition's gains on seeds disjoint from the evaluation's: ``python -m carx_jax.tune_pid``.

Objective: the per-episode mean goal NLL summed over the outputs, averaged over
the tuning episodes (the task metric every condition is scored and paired on;
no control-effort term: the input limits bound the effort already, and a
weight on it would tune the PID for another task than the one it is compared
on). An episode that diverges makes a gain set's objective infinite.

Episodes are drawn from ``seed`` 1 (the engine's runs use seed 0 unless told
otherwise), and the search is deterministic: a fixed set of candidates and a
fixed order of moves, every gain rounded to 3 significant digits, ties broken
by the first candidate. Gains are searched in log10 space, one (kp, ki, kd) per
output:

  1. random search: ``samples`` gain sets drawn log-uniformly within ``BOUNDS``
     (NumPy ``default_rng(search_seed)``), evaluated as vectorised engine batches
     (:func:`carx_jax.montecarlo.run_jobs`: one compiled program for many gain sets);
  2. compass search from the best of them: each round evaluates the 2 x 3 x outputs
     gain sets one step (a factor ``2**step``) away along one gain, moves to the best
     if it improves, else halves the step, until the step is below ``min_step``.

``--write`` writes the result into ``configs/condition/pid.yaml`` with the command
that produced it. Other plants: pass overrides as for ``carx-jax`` (``plant.mass=...``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

TUNE_SEED = 1  # the episodes' noise seed (the evaluation's default is 0)
SEARCH_SEED = 0  # the random search's own generator
EPISODES = 200
SAMPLES = 2048
BATCH = 512  # gain sets per engine call of the random search
MIN_STEP = 1 / 16  # in log2 units: stop once a move would change a gain by less than 2**(1/16) (4.4%)
SIG_DIGITS = 3
#: (low, high) of each gain, searched log-uniformly
BOUNDS = {"kp": (1e-2, 1e1), "ki": (1e-3, 1e1), "kd": (1e-2, 1e1)}
GAINS = tuple(BOUNDS)
COMMAND = "python -m carx_jax.tune_pid --write"


class Result(NamedTuple):
    gains: dict[str, tuple[float, ...]]  # kp, ki, kd: one per output
    objective: float  # mean over the tuning episodes of the summed per-episode mean goal NLL
    random_best: float  # the best objective of the random search
    evaluations: int  # gain sets evaluated
    rounds: int  # compass-search rounds
    seconds: float
    settings: dict  # what the search was run with


def round_sig(x: np.ndarray, digits: int = SIG_DIGITS) -> np.ndarray:
    """Each entry rounded to ``digits`` significant digits (as written in the preset)."""
    return np.array([float(f"{v:.{digits}g}") for v in np.ravel(x)]).reshape(np.shape(x))


def base_config(overrides: Sequence[str] = (), episodes: int = EPISODES, seed: int = TUNE_SEED):
    """The run the gains are scored on: ``overrides`` composed as for ``carx-jax``, one pid condition,
    ``episodes`` episodes of ``seed``, no trajectories, figures or progress."""
    from carx_jax import ConditionConfig, load_config
    from carx_jax.checks import ConfigError

    if seed == 0:
        raise ConfigError("seed", seed, "must not be 0, the seed the engine's runs evaluate on")
    cfg = load_config(list(overrides))
    return dataclasses.replace(
        cfg, seed=seed, episodes=episodes, conditions=(ConditionConfig("pid", "pid", {}),),
        mc=dataclasses.replace(cfg.mc, keep_trajectories=0, progress="off", chunk_size=episodes),
        output=dataclasses.replace(cfg.output, figures=False), stats=dataclasses.replace(cfg.stats, reference=None))


def _with_gains(cfg, x: np.ndarray):
    """``cfg`` with its pid condition's gains from the log10 vector x = (log kp, log ki, log kd), each (outputs,)."""
    from carx_jax import ConditionConfig

    g = 10.0 ** x.reshape(len(GAINS), -1)
    settings = {name: [float(v) for v in row] for name, row in zip(GAINS, round_sig(g))}
    return dataclasses.replace(cfg, conditions=(ConditionConfig("pid", "pid", settings),))


def objective(cfg, xs: np.ndarray) -> np.ndarray:
    """The objective of each log10 gain vector in ``xs`` (candidates, 3 * outputs), in one engine call."""
    from carx_jax import montecarlo

    results = montecarlo.run_jobs([_with_gains(cfg, x) for x in xs])
    out = np.empty(len(xs))
    for i, res in enumerate(results):
        r = res["pid"]
        nll = r.summaries["mean_goal_nll"].sum(axis=1)
        out[i] = nll.mean() if np.all(r.summaries["finite"]) and np.all(np.isfinite(nll)) else np.inf
    return out


def _snap(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """x clipped to the bounds and moved onto the written (rounded) gains, in log10."""
    return np.log10(round_sig(10.0 ** np.clip(x, lo, hi)))


def tune(overrides: Sequence[str] = (), *, episodes: int = EPISODES, samples: int = SAMPLES, batch: int = BATCH,
         min_step: float = MIN_STEP, seed: int = TUNE_SEED, search_seed: int = SEARCH_SEED,
         max_rounds: int = 200, log=None) -> Result:
    """Run the search (module docstring) and return the best gains found."""
    t0 = time.perf_counter()
    cfg = base_config(overrides, episodes, seed)
    n = cfg.signals.n_outputs
    lo = np.repeat([math.log10(BOUNDS[g][0]) for g in GAINS], n)
    hi = np.repeat([math.log10(BOUNDS[g][1]) for g in GAINS], n)
    say = log or (lambda msg: None)

    rng = np.random.default_rng(search_seed)
    xs = _snap(rng.uniform(lo, hi, size=(samples, lo.size)), lo, hi)
    fs = np.concatenate([objective(cfg, xs[i:i + batch]) for i in range(0, samples, batch)])
    best = int(np.argmin(fs))
    x, f = xs[best], float(fs[best])
    random_best, evaluations = f, samples
    say(f"random search: {samples} gain sets, best {f:.6f}")

    step, rounds = 1.0, 0  # log2 units
    eye = np.eye(lo.size)
    while step >= min_step and rounds < max_rounds:
        moves = np.concatenate([eye, -eye]) * step * math.log10(2.0)
        cand = _snap(x + moves, lo, hi)
        fc = objective(cfg, cand)
        evaluations += len(cand)
        rounds += 1
        k = int(np.argmin(fc))
        if fc[k] < f:
            x, f = cand[k], float(fc[k])
            say(f"round {rounds}: step 2**{step:g}, moved, {f:.6f}")
        else:
            step /= 2
            say(f"round {rounds}: no better neighbour, step 2**{step:g}")

    g = round_sig(10.0 ** x.reshape(len(GAINS), n))
    gains = {name: tuple(float(v) for v in row) for name, row in zip(GAINS, g)}
    settings = {"overrides": list(overrides), "episodes": episodes, "samples": samples, "seed": seed,
                "search_seed": search_seed, "min_step": min_step, "bounds": BOUNDS}
    return Result(gains, f, random_best, evaluations, rounds, time.perf_counter() - t0, settings)


def preset_text(result: Result, command: str = COMMAND) -> str:
    """configs/condition/pid.yaml for ``result``."""
    s = result.settings
    lines = [
        "# One PID per output (derivative on the measurement, anti-windup by clamping, output clipped",
        "# to the input limits): carx_jax/controllers/pid.py. The gains were tuned on the paper's plant by",
        f"#   {command}",
        f"# on {s['episodes']} episodes of seed {s['seed']} (the runs evaluate on seed 0): {s['samples']} random",
        f"# gain sets (search seed {s['search_seed']}), then a compass search; objective: the mean over episodes",
        f"# of the per-episode mean goal NLL summed over the outputs ({result.objective:.6f} at these gains).",
        "controller: pid",
        "settings:",
    ]
    lines += [f"  {name}: [{', '.join(repr(v) for v in result.gains[name])}]" for name in GAINS]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m carx_jax.tune_pid", description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="config overrides, as for carx-jax (default: the paper's plant)")
    parser.add_argument("--episodes", type=int, default=EPISODES)
    parser.add_argument("--samples", type=int, default=SAMPLES)
    parser.add_argument("--seed", type=int, default=TUNE_SEED, help="the tuning episodes' seed (not 0)")
    parser.add_argument("--write", action="store_true", help="write the gains into configs/condition/pid.yaml")
    args = parser.parse_args(argv)

    from carx_jax.engine.process import split_host_devices

    split_host_devices()  # as the carx-jax command does (before JAX starts its backend)
    from carx_jax import conditions
    from carx_jax.checks import ConfigError

    try:
        result = tune(args.overrides, episodes=args.episodes, samples=args.samples, seed=args.seed,
                      log=lambda msg: print(msg, file=sys.stderr))
    except ConfigError as err:
        print(f"tune_pid: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({**result._asdict(), "gains": {k: list(v) for k, v in result.gains.items()}}, indent=2))
    if args.write:
        path = conditions.preset_dir() / "pid.yaml"
        path.write_text(preset_text(result))
        print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
