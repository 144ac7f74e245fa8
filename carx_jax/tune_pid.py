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

``--write`` writes the result into ``configs/condition/<preset>.yaml`` (``--preset``,
default ``pid``) with the command that produced it and the settings it was run with
(a ``# tune_pid:`` JSON line that :func:`recorded_settings` reads back, so that a test
can rerun it). Other plants: pass overrides as for ``carx-jax``; the shipped presets are

    python -m carx_jax.tune_pid --write                                    # pid: the paper's plant
    python -m carx_jax.tune_pid --write --preset pid_chain3 plant.mass=[1.0,1.0,1.0] ...  # the 3-mass chain
    python -m carx_jax.tune_pid --write --preset pid_published experiment=published_code
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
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
PRESET = "pid"
SETTINGS_TAG = "# tune_pid: "  # the preset's line holding the settings it was tuned with, as JSON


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


def command(preset: str = PRESET, settings: dict | None = None) -> str:
    """The shell command that reruns the tuning of ``settings`` (a Result's) and writes ``preset``."""
    s = settings or {}
    words = [COMMAND]
    if preset != PRESET:
        words.append(f"--preset {shlex.quote(preset)}")
    for option, key, default in (("--episodes", "episodes", EPISODES), ("--samples", "samples", SAMPLES),
                                 ("--seed", "seed", TUNE_SEED), ("--search-seed", "search_seed", SEARCH_SEED),
                                 ("--min-step", "min_step", MIN_STEP)):
        if s.get(key, default) != default:
            words.append(f"{option} {s[key]!r}")
    words += [shlex.quote(o) for o in s.get("overrides", ())]
    return " ".join(words)


def recorded_settings(text: str) -> dict:
    """The keyword arguments of :func:`tune` that a preset written by ``--write`` was tuned with."""
    for line in text.splitlines():
        if line.startswith(SETTINGS_TAG):
            s = json.loads(line[len(SETTINGS_TAG):])
            return {"overrides": tuple(s["overrides"]), **{k: s[k] for k in
                                                            ("episodes", "samples", "seed", "search_seed", "min_step")}}
    raise ValueError(f"no {SETTINGS_TAG.strip()!r} line: not a preset written by tune_pid --write")


def preset_text(result: Result, preset: str = PRESET) -> str:
    """configs/condition/<preset>.yaml for ``result``."""
    s = result.settings
    plant = "on the plant and goals that the overrides set" if s["overrides"] else "on the paper's plant"
    recorded = {k: (list(s[k]) if k == "overrides" else s[k])
                for k in ("overrides", "episodes", "samples", "seed", "search_seed", "min_step")}
    lines = [
        "# One PID per output (derivative on the measurement, anti-windup by clamping, output clipped",
        "# to the input limits): carx_jax/controllers/pid.py.",
        f"# The gains were tuned {plant}, by",
        f"#   {command(preset, s)}",
        f"# on {s['episodes']} episodes of seed {s['seed']} (the runs evaluate on seed 0): {s['samples']} random",
        f"# gain sets (search seed {s['search_seed']}), then a compass search; objective: the mean over episodes",
        f"# of the per-episode mean goal NLL summed over the outputs ({result.objective:.6f} at these gains).",
        SETTINGS_TAG + json.dumps(recorded),
        "controller: pid",
        "settings:",
    ]
    lines += [f"  {name}: [{', '.join(repr(v) for v in result.gains[name])}]" for name in GAINS]
    return "\n".join(lines) + "\n"


def preset_path(name: str):
    """Where ``--write --preset name`` writes: configs/condition/<name>.yaml."""
    from carx_jax import conditions

    return conditions.preset_dir() / f"{name}.yaml"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m carx_jax.tune_pid", description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="config overrides, as for carx-jax (default: the paper's plant)")
    parser.add_argument("--episodes", type=int, default=EPISODES)
    parser.add_argument("--samples", type=int, default=SAMPLES)
    parser.add_argument("--seed", type=int, default=TUNE_SEED, help="the tuning episodes' seed (not 0)")
    parser.add_argument("--search-seed", type=int, default=SEARCH_SEED, help="the random search's generator")
    parser.add_argument("--min-step", type=float, default=MIN_STEP, help="the compass search's last step (log2)")
    parser.add_argument("--preset", default=PRESET, help="the preset --write writes: configs/condition/PRESET.yaml")
    parser.add_argument("--write", action="store_true", help="write the gains into configs/condition/PRESET.yaml")
    args = parser.parse_args(argv)

    from carx_jax.engine.process import split_host_devices

    split_host_devices()  # as the carx-jax command does (before JAX starts its backend)
    from carx_jax.checks import ConfigError

    try:
        if not args.preset or not all(c.isalnum() or c in "_-" for c in args.preset):
            raise ConfigError("--preset", args.preset, "must be a name of letters, digits, '_' or '-'")
        result = tune(args.overrides, episodes=args.episodes, samples=args.samples, seed=args.seed,
                      search_seed=args.search_seed, min_step=args.min_step,
                      log=lambda msg: print(msg, file=sys.stderr))
    except ConfigError as err:
        print(f"tune_pid: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({**result._asdict(), "gains": {k: list(v) for k, v in result.gains.items()}}, indent=2))
    if args.write:
        path = preset_path(args.preset)
        path.write_text(preset_text(result, args.preset))
        print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
