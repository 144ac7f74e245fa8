"""``carx-jax-bench``: throughput of the batched engine against a plain per-episode loop.

Measures, in one run, on the paper experiment (float64, 999-point grid, 90
steps, 120 substeps, both conditions on common noise):

* episodes/s of :func:`carx_jax.montecarlo.run` at several episode counts, the
  first (compiling) call timed apart from a second, warm call;
* a cold process: ``python -c`` that imports, compiles and runs 10 000 episodes
  per condition, timed from outside (the target: under 5 s on 2 cores);
* the plain per-episode NumPy loop of :mod:`carx_jax.numpy_loop` on a few episodes, and the ratio;
* float32 against float64: speed and the largest change in the summary statistics
  (:mod:`carx_jax.bench_drift`);
* with ``--peer`` only: the Numba peers of the engine's algorithm (:mod:`carx_jax.peer`, the exact
  and the fast kernel), checked against the engine and timed beside it (``peer.json``);
* cost against the number of steps; each condition preset alone (``--conditions``); the peak
  resident memory;
* with ``--newton`` only: the planner's Newton iterations alone, on one core, against the core's
  float64 peak (:mod:`carx_jax.bench_newton`, ``newton.json``).

Writes ``bench.json`` and ``bench.png`` into ``--out`` (default ``results/bench``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import resource
import subprocess
import sys
import time

import jax
import numpy as np

import carx_jax
from carx_jax import controllers, io, montecarlo, numpy_loop
from carx_jax.config import ExperimentConfig
from carx_jax.engine.process import split_host_devices
from carx_jax.engine.program import clear_compiled


def _cfg(episodes: int, steps: int = 90, dtype: str = "float64", chunk: int | None = None) -> ExperimentConfig:
    """The paper experiment with the default chunk size (as ``carx-jax`` runs it), no figures."""
    base = ExperimentConfig(episodes=episodes, steps=steps, dtype=dtype)
    chunk = base.mc.chunk_size if chunk is None else min(chunk, episodes)
    return dataclasses.replace(
        base,
        mc=dataclasses.replace(base.mc, chunk_size=chunk, progress="off", keep_trajectories=0),
        output=dataclasses.replace(base.output, figures=False),
    )


def time_engine(episodes: int, steps: int = 90, dtype: str = "float64") -> dict:
    """First (compiling) and second (warm) call of the engine, both conditions."""
    cfg = _cfg(episodes, steps, dtype)
    # a first call compiles: forget what earlier measurements of the same shapes compiled
    clear_compiled()
    jax.clear_caches()
    t0 = time.perf_counter()
    montecarlo.run(cfg)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = montecarlo.run(cfg)
    warm = time.perf_counter() - t0
    total = episodes * len(cfg.conditions)
    return {
        "episodes_per_condition": episodes,
        "steps": steps,
        "dtype": dtype,
        "first_call_s": first,
        "compile_s": max(first - warm, 0.0),
        "warm_s": warm,
        "episodes_per_s": total / warm,
        "results": results,
    }


def cold_process(episodes: int = 10000, cache: str = "off") -> dict:
    """A fresh Python process: import, compile, run both conditions (timed from outside)."""
    code = (
        "import dataclasses, carx_jax; from carx_jax import montecarlo as mc\n"
        "from carx_jax.engine.process import enable_compile_cache\n"
        f"enable_compile_cache({cache!r})\n"
        f"cfg = carx_jax.ExperimentConfig(episodes={episodes})\n"
        "cfg = dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, progress='off', keep_trajectories=0),"
        " output=dataclasses.replace(cfg.output, figures=False))\n"
        "mc.run(cfg)\n"
    )
    return {"episodes_per_condition": episodes, "compile_cache": cache, "wall_s": new_process_seconds(code)}


def first_and_warm(cfg, best_of: int = 1, quick_s: float = 5.0) -> tuple[float, float]:
    """Seconds of a first call of ``montecarlo.run(cfg)`` (compiled programs forgotten first, so it
    compiles) and of a warm one: the best of ``best_of`` warm calls where the first warm call takes
    under ``quick_s`` (a shared VM varies by 10-20%), else that one call."""
    clear_compiled()
    t0 = time.perf_counter()
    montecarlo.run(cfg)
    first = time.perf_counter() - t0
    warm = float("inf")
    for _ in range(best_of):
        t0 = time.perf_counter()
        montecarlo.run(cfg)
        warm = min(warm, time.perf_counter() - t0)
        if warm >= quick_s:
            break
    return first, warm


def new_process_seconds(code: str) -> float:
    """Wall seconds of ``python -c code`` in a new process with one XLA device per core, as the
    carx-jax command sets it (timed from outside: import and compilation included)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("XLA_")}
    split_host_devices(env)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, env=env)
    return time.perf_counter() - t0


def memory_run(episodes: int) -> dict:
    """Peak resident memory of a new process running ``episodes`` per condition (no figures)."""
    code = (
        "import dataclasses, resource, carx_jax; from carx_jax import montecarlo as mc\n"
        f"cfg = carx_jax.ExperimentConfig(episodes={episodes})\n"
        "cfg = dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, progress='off'),"
        " output=dataclasses.replace(cfg.output, figures=False))\n"
        "mc.run(cfg)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
    )
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return {
        "episodes_per_condition": episodes,
        "wall_s": time.perf_counter() - t0,
        "peak_rss_mib": int(out.stdout.split()[-1]) / 1024,
    }


def time_numpy_loop(episodes: int = 3) -> dict:
    """The plain per-episode NumPy loop (:mod:`carx_jax.numpy_loop`) on a few episodes per condition."""
    cfg = ExperimentConfig(episodes=episodes)
    noise = np.asarray(carx_jax.episode_noise(cfg.seed, np.arange(episodes), cfg.steps, cfg.n_agents))
    t0 = time.perf_counter()
    for condition in cfg.condition_names:
        one = cfg.with_condition(condition)
        for e in range(episodes):
            numpy_loop.episode(noise[e], one)
    seconds = time.perf_counter() - t0
    total = episodes * len(cfg.conditions)
    return {"episodes": total, "seconds": seconds, "episodes_per_s": total / seconds}


SURVEY_PLAN_EPISODES = 1000


def time_conditions(names, episodes: int = 5000, skip_unfit: bool = False,
                    plan_episodes: int | None = None) -> list[dict]:
    """Each condition preset alone on the paper's plant: first call and warm episodes/s (``--conditions``;
    the best of three warm calls where one takes under 5 s).

    With ``skip_unfit`` a preset made for another plant (``pid_chain3``'s three gains) is skipped with a
    line saying why; otherwise its ConfigError stops the benchmark before anything is timed. With
    ``plan_episodes``, a preset that plans more than one step ahead runs at most that many episodes
    (its row says how many).
    """
    from carx_jax.checks import ConfigError

    default_chunk = _cfg(episodes).mc.chunk_size  # auto: each condition's own (controllers.chunk_size)
    rows = []
    for entry in names:
        name, chunk = _condition_entry(entry)
        n = episodes
        try:
            cfg = dataclasses.replace(_cfg(n, chunk=chunk), conditions=(name,))
            controllers.build(cfg.condition(name).controller, cfg.settings(name), cfg.context(name))
        except ConfigError as err:
            if not skip_unfit:
                raise
            print(f"  {name:>20}: skipped, it does not fit the paper's plant ({err})", flush=True)
            continue
        horizon = getattr(cfg.settings(name), "horizon", 1)
        if plan_episodes is not None and horizon > 1 and n > plan_episodes:
            n = plan_episodes
            cfg = dataclasses.replace(_cfg(n, chunk=chunk), conditions=(name,))
            print(f"  {name:>20}: plans {horizon} steps ahead, timed on {n} episodes (name it in --conditions "
                  "to time it on --condition-episodes)", flush=True)
        first, warm = first_and_warm(cfg, best_of=3)
        controller = cfg.conditions[0].controller
        rows.append({"condition": name, "controller": controller, "episodes": n,
                     "chunk_setting": cfg.mc.chunk_size, "chunk_size": min(cfg.chunk_episodes, n),
                     "first_call_s": first, "warm_s": warm, "episodes_per_s": n / warm})
        label = name if chunk is None else f"{name} @ chunk {chunk}"
        print(f"  {label:>20} ({controller}, chunks of {rows[-1]['chunk_size']}): first call {first:6.2f} s, "
              f"warm {warm:6.3f} s, {n / warm:10,.0f} episodes/s", flush=True)
    ref = next((r for r in rows if r["condition"] == "coupled" and r["chunk_setting"] == default_chunk), None)
    if ref is not None:
        for r in rows:
            r["throughput_vs_coupled"] = r["episodes_per_s"] / ref["episodes_per_s"]
        print("  episodes/s against coupled (the paper agent): " + ", ".join(
            f"{r['condition']}{'' if r['chunk_setting'] == default_chunk else ' @ ' + str(r['chunk_size'])} "
            f"{r['throughput_vs_coupled']:.1f}x" for r in rows), flush=True)
    return rows


def _survey(every: bool) -> dict:
    """``time_conditions``' options when ``--conditions all`` surveys every preset."""
    return {"skip_unfit": every, "plan_episodes": SURVEY_PLAN_EPISODES if every else None}


def _names(text: str) -> list[str]:
    """The entries of a comma-separated option, blanks dropped."""
    return [c.strip() for c in text.split(",") if c.strip()]


def _condition_entry(entry: str) -> tuple[str, int | None]:
    """``name`` or ``name@chunk`` (a condition timed with ``mc.chunk_size=chunk``)."""
    if "@" not in entry:
        return entry, None
    name, _, chunk = entry.partition("@")
    if not chunk.isdigit() or int(chunk) < 1:
        raise SystemExit(f"carx-jax-bench: --conditions entry {entry!r}: the chunk after '@' must be an integer >= 1")
    return name, int(chunk)


def _plot(bench: dict, path: pathlib.Path) -> None:
    from matplotlib.figure import Figure

    from carx_jax.plots import save_figure

    fig = Figure(figsize=(10, 4), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    rows = bench["engine"]
    n = [2 * r["episodes_per_condition"] for r in rows]
    ax1.loglog(n, [r["warm_s"] for r in rows], "o-", label="engine, warm")
    ax1.loglog(n, [r["first_call_s"] for r in rows], "s--", label="engine, first call (compiles)")
    if bench.get("numpy_loop"):
        per = 1.0 / bench["numpy_loop"]["episodes_per_s"]
        ax1.loglog(n, [per * k for k in n], ":", label="NumPy loop (extrapolated)")
    ax1.set_xlabel("episodes (both conditions)")
    ax1.set_ylabel("seconds")
    ax1.legend(fontsize="small")
    ax1.grid(True, alpha=0.3)
    st = bench["steps"]
    ax2.plot([r["steps"] for r in st], [r["warm_s"] for r in st], "o-")
    ax2.set_xlabel(f"steps per episode ({st[0]['episodes_per_condition']} episodes per condition)")
    ax2.set_ylabel("seconds (warm)")
    ax2.grid(True, alpha=0.3)
    fig.suptitle(f"carx-jax benchmark on {bench['device']}")
    save_figure(fig, path)


def full(out: pathlib.Path, counts: list[int], quick: bool, numpy_episodes: int, conditions: str,
         condition_episodes: int, memory_episodes: int) -> None:
    """The default ``carx-jax-bench``: every measurement of the module docstring, into ``bench.json``
    and ``bench.png`` under ``out``."""
    from carx_jax import bench_drift

    bench: dict = {"device": str(jax.devices()[0]), "devices": len(jax.devices()), "cpu_count": os.cpu_count(),
                   "jax": jax.__version__}
    print(f"carx-jax-bench on {bench['device']} ({os.cpu_count()} cores)", flush=True)
    rows = []
    for n in counts:
        r = time_engine(n)
        r.pop("results")
        rows.append(r)
        print(
            f"  {2 * n:>8} episodes: first call {r['first_call_s']:7.2f} s, warm {r['warm_s']:7.3f} s, "
            f"{r['episodes_per_s']:10,.0f} episodes/s",
            flush=True,
        )
    bench["engine"] = rows
    if not quick:
        import tempfile

        bench["cold_process_10000_per_condition"] = cold_process(10000)
        with tempfile.TemporaryDirectory() as cache:
            cold_process(10000, cache)  # fills the persistent compilation cache
            bench["cached_process_10000_per_condition"] = cold_process(10000, cache)
        print(f"  new process, 2 x 10000 episodes incl. import and compile: "
              f"{bench['cold_process_10000_per_condition']['wall_s']:.2f} s; with a warm compilation cache: "
              f"{bench['cached_process_10000_per_condition']['wall_s']:.2f} s", flush=True)
    loop = time_numpy_loop(numpy_episodes)
    bench["numpy_loop"] = loop
    if loop:
        best = max(r["episodes_per_s"] for r in rows)
        bench["speedup_vs_numpy_loop"] = best / loop["episodes_per_s"]
        print(f"  NumPy loop: {loop['episodes_per_s']:.2f} episodes/s; engine/loop = "
              f"{bench['speedup_vs_numpy_loop']:,.0f}x", flush=True)
    bench["float32"] = bench_drift.float32_drift(min(2000, max(counts)))
    f32 = bench["float32"]
    print(f"  float32: {f32['speedup_float32']:.2f}x the float64 speed; largest statistic change "
          f"{f32['largest_statistic_change']['abs']:.2e} ({f32['largest_statistic_change']['statistic']})", flush=True)
    bench["float32_horizons"] = bench_drift.horizon_drift(episodes=50 if quick else 200)
    steps_rows = []
    for steps in (30, 90, 270):
        r = time_engine(1000 if not quick else 100, steps=steps)
        r.pop("results")
        steps_rows.append(r)
    bench["steps"] = steps_rows
    if conditions != "none":
        from carx_jax.conditions import preset_names

        names = preset_names() if conditions == "all" else _names(conditions)
        bench["conditions"] = time_conditions(names, 500 if quick else condition_episodes,
                                              **_survey(conditions == "all"))
    bench["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if memory_episodes:
        bench["memory_run"] = memory_run(memory_episodes)
        m = bench["memory_run"]
        print(f"  new process, {m['episodes_per_condition']} episodes per condition: {m['wall_s']:.0f} s, "
              f"peak resident memory {m['peak_rss_mib']:.0f} MiB", flush=True)
    print(f"  peak resident memory: {bench['peak_rss_mib']:.0f} MiB", flush=True)
    out = pathlib.Path(out)
    io.write_json(out / "bench.json", json.loads(json.dumps(bench)))
    _plot(bench, out / "bench.png")
    print(f"wrote {out / 'bench.json'} and {out / 'bench.png'}")


def main(argv=None) -> int:
    """``carx-jax-bench`` (its arguments and modes: :mod:`carx_jax.bench_cli`)."""
    from carx_jax.bench_cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
