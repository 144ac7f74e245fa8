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

import argparse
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="carx-jax-bench", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    parser.add_argument(
        "--episodes", default="1,100,1000,10000,100000", help="episode counts per condition, comma separated"
    )
    parser.add_argument("--numpy-episodes", type=int, default=3, help="episodes per condition of the NumPy loop")
    parser.add_argument("--quick", action="store_true", help="small sizes only (a smoke run)")
    parser.add_argument(
        "--memory-episodes", type=int, default=0,
        help="also run this many episodes per condition in a new process and report its peak memory",
    )
    parser.add_argument("--conditions", default="all",
                        help="condition presets to time one by one (comma separated, 'all' or 'none'; default all); "
                             "name@N times that preset with mc.chunk_size=N")
    parser.add_argument("--condition-episodes", type=int, default=20000, help="episodes of each timed condition")
    parser.add_argument("--only-conditions", action="store_true",
                        help="only time the condition presets one by one (writes conditions.json)")
    parser.add_argument("--only-drift", action="store_true",
                        help="only the float32 drift over 90, 1000 and 10000 steps (writes drift.json)")
    parser.add_argument("--peer", action="store_true",
                        help="only check the Numba peer (carx_jax.peer) against the engine and time both "
                             "(writes peer.json; needs pip install -e .[bench])")
    parser.add_argument("--peer-episodes", type=int, default=20000, help="episodes per condition of --peer")
    parser.add_argument("--plants", action="store_true",
                        help="only time every plant (coupled and uncoupled; warm, and a new process with compilation)")
    parser.add_argument("--optimizers", action="store_true",
                        help="only time the one-step optimisers (stationary, exact, grid) on the paper's experiment")
    parser.add_argument("--horizon", action="store_true",
                        help="only time planning H steps ahead (H = 1, 2, 3, 5, 10; newton, the nested solvers, optax)")
    parser.add_argument("--horizon-target", action="store_true",
                        help="only run issue 10's target work in a new process: H = 5 newton, jacobi x 3, "
                             "10 000 episodes per condition (or --target-episodes), compilation included; "
                             "writes horizon_target.json")
    parser.add_argument("--target-episodes", type=int, default=None,
                        help="episodes per condition of --horizon-target (default 10000, the target's)")
    parser.add_argument("--target-overrides", default="",
                        help="--horizon-target: config overrides added to the target's case (space separated, e.g. "
                             "'agent.nested.steps=4'); the run then writes horizon_target_variant.json")
    parser.add_argument("--newton", action="store_true",
                        help="only time the planner's Newton iterations alone on 512 random causal problems (H = 5), "
                             "one core, with XLA's operation count and a float64 matrix product's speed beside it "
                             "(a new process; writes newton.json)")
    parser.add_argument("--newton-problems", type=int, default=512, help="problems per call of --newton")
    parser.add_argument("--kernels", metavar="NAMES", default=None,
                        help="only trace a warm run of each named condition preset (comma separated; name@N: chunks "
                             "of N) and rank its kernels with the source lines behind them (writes kernels.json)")
    parser.add_argument("--kernel-episodes", type=int, default=2000, help="episodes per condition of --kernels")
    parser.add_argument("--gpu-report", action="store_true",
                        help="only time the engine on this machine's GPU against the chunk size (one chunk per "
                             "condition, 10^3 to 10^6 episodes; the paper's experiment and H = 5 planning); "
                             "writes gpu.json")
    parser.add_argument("--gpu-sizes", default="1000,10000,100000,1000000",
                        help="--gpu-report: chunk sizes of the paper's experiment (comma separated, or none)")
    parser.add_argument("--gpu-planning-sizes", default="1000,10000,100000",
                        help="--gpu-report: chunk sizes of the H = 5 planning case (comma separated, or none)")
    parser.add_argument("--gpu-max-s", type=float, default=60.0,
                        help="--gpu-report: a case stops growing after a warm call longer than this (seconds)")
    parser.add_argument("--allow-cpu", action="store_true",
                        help="--gpu-report: run on the CPU when there is no GPU (to check the script)")
    parser.add_argument("--variant-episodes", type=int, default=10000,
                        help="episodes per condition of --plants, --optimizers and --horizon")
    args = parser.parse_args(argv)
    if args.newton:
        if args.newton_problems < 1:
            parser.error(f"--newton-problems: {args.newton_problems} is not an integer >= 1")
        from carx_jax import bench_newton

        return bench_newton.run_in_new_process(pathlib.Path(args.out), 32 if args.quick else args.newton_problems)
    if args.kernels is not None:
        from carx_jax import bench_kernels

        bench_kernels.enable_kernel_events()  # before JAX starts its backend, as the device count
    split_host_devices()  # as the carx-jax command does (before JAX starts its backend)
    if args.kernels is not None:
        names = _names(args.kernels)
        if not names:
            parser.error("--kernels: name at least one condition preset (e.g. --kernels coupled,lqg)")
        from carx_jax.checks import ConfigError

        try:
            bench_kernels.run(names, 200 if args.quick else args.kernel_episodes, pathlib.Path(args.out))
        except ConfigError as err:
            parser.error(f"--kernels: {err}")
        return 0
    if args.gpu_report:
        from carx_jax import bench_gpu

        try:
            sizes = {"paper": bench_gpu.parse_sizes("1000,10000" if args.quick else args.gpu_sizes, "--gpu-sizes"),
                     "planning": bench_gpu.parse_sizes("1000" if args.quick else args.gpu_planning_sizes,
                                                       "--gpu-planning-sizes")}
        except ValueError as err:
            parser.error(str(err))
        if not args.gpu_max_s > 0:
            parser.error(f"--gpu-max-s: {args.gpu_max_s} is not a number of seconds > 0")
        try:
            bench_gpu.run(pathlib.Path(args.out), sizes, args.gpu_max_s, allow_cpu=args.allow_cpu)
        except bench_gpu.NoGPU as err:
            parser.error(f"--gpu-report: {err}")
        return 0
    if args.peer:
        from carx_jax import bench_peer

        bench_peer.peer_bench(500 if args.quick else args.peer_episodes, pathlib.Path(args.out))
        return 0
    if args.horizon_target:
        from carx_jax import bench_variants

        episodes = args.target_episodes if args.target_episodes is not None else (
            200 if args.quick else bench_variants.TARGET_EPISODES)
        if episodes < 1:
            parser.error(f"--target-episodes: {episodes} is not an integer >= 1")
        from carx_jax.checks import ConfigError

        try:
            bench_variants.run_target(episodes, pathlib.Path(args.out), args.target_overrides.split())
        except ConfigError as err:
            parser.error(f"--target-overrides: {err}")
        return 0
    if args.plants or args.optimizers or args.horizon:
        from carx_jax import bench_variants

        for kind in ("plants", "optimizers", "horizon"):
            if getattr(args, kind):
                bench_variants.run(kind, 200 if args.quick else args.variant_episodes, pathlib.Path(args.out))
        return 0
    from carx_jax import bench_drift

    if args.only_drift:
        out = pathlib.Path(args.out)
        io.write_json(out / "drift.json", json.loads(json.dumps({"horizons": bench_drift.horizon_drift()})))
        print(f"wrote {out / 'drift.json'}")
        return 0
    if args.only_conditions:
        from carx_jax.conditions import preset_names

        names = preset_names() if args.conditions in ("all", "none") else _names(args.conditions)
        print(f"carx-jax-bench --only-conditions on {jax.devices()[0]} ({os.cpu_count()} cores)", flush=True)
        rows = time_conditions(names, 500 if args.quick else args.condition_episodes,
                               **_survey(args.conditions in ("all", "none")))
        out = pathlib.Path(args.out)
        io.write_json(out / "conditions.json", json.loads(json.dumps(
            {"device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "jax": jax.__version__,
             "conditions": rows})))
        print(f"wrote {out / 'conditions.json'}")
        return 0
    counts = [1, 100] if args.quick else [int(x) for x in args.episodes.split(",")]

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
    if not args.quick:
        import tempfile

        bench["cold_process_10000_per_condition"] = cold_process(10000)
        with tempfile.TemporaryDirectory() as cache:
            cold_process(10000, cache)  # fills the persistent compilation cache
            bench["cached_process_10000_per_condition"] = cold_process(10000, cache)
        print(f"  new process, 2 x 10000 episodes incl. import and compile: "
              f"{bench['cold_process_10000_per_condition']['wall_s']:.2f} s; with a warm compilation cache: "
              f"{bench['cached_process_10000_per_condition']['wall_s']:.2f} s", flush=True)
    loop = time_numpy_loop(args.numpy_episodes)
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
    bench["float32_horizons"] = bench_drift.horizon_drift(episodes=50 if args.quick else 200)
    steps_rows = []
    for steps in (30, 90, 270):
        r = time_engine(1000 if not args.quick else 100, steps=steps)
        r.pop("results")
        steps_rows.append(r)
    bench["steps"] = steps_rows
    if args.conditions != "none":
        from carx_jax.conditions import preset_names

        names = preset_names() if args.conditions == "all" else _names(args.conditions)
        bench["conditions"] = time_conditions(names, 500 if args.quick else args.condition_episodes,
                                              **_survey(args.conditions == "all"))
    bench["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.memory_episodes:
        bench["memory_run"] = memory_run(args.memory_episodes)
        m = bench["memory_run"]
        print(f"  new process, {m['episodes_per_condition']} episodes per condition: {m['wall_s']:.0f} s, "
              f"peak resident memory {m['peak_rss_mib']:.0f} MiB", flush=True)
    print(f"  peak resident memory: {bench['peak_rss_mib']:.0f} MiB", flush=True)
    out = pathlib.Path(args.out)
    io.write_json(out / "bench.json", json.loads(json.dumps(bench)))
    _plot(bench, out / "bench.png")
    print(f"wrote {out / 'bench.json'} and {out / 'bench.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
