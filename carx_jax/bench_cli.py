"""``carx-jax-bench``'s command line: its arguments, checked before anything is timed, and the mode
each selects (the default benchmark is :func:`carx_jax.bench.full`; each ``--only``-style mode has its
own module: ``bench_drift``, ``bench_gpu``, ``bench_kernels``, ``bench_layout``, ``bench_newton``,
``bench_peer``, ``bench_variants``)."""

from __future__ import annotations

import argparse
import json
import os
import pathlib

import jax

from carx_jax import bench, io
from carx_jax.engine.process import split_host_devices


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``carx-jax-bench``."""
    parser = argparse.ArgumentParser(prog="carx-jax-bench", description=bench.__doc__.splitlines()[0])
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
    parser.add_argument("--layout", action="store_true",
                        help="only time the paper agent's belief update and control choice with the episodes first "
                             "(vmap, as the engine runs them) and last, one core, and check their bits (a new "
                             "process; writes layout.json)")
    parser.add_argument("--layout-lanes", type=int, default=1008, help="agents side by side in --layout")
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
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.newton:
        if args.newton_problems < 1:
            parser.error(f"--newton-problems: {args.newton_problems} is not an integer >= 1")
        from carx_jax import bench_newton

        return bench_newton.run_in_new_process(pathlib.Path(args.out), 32 if args.quick else args.newton_problems)
    if args.layout:
        if args.layout_lanes < 1:
            parser.error(f"--layout-lanes: {args.layout_lanes} is not an integer >= 1")
        from carx_jax import bench_layout

        return bench_layout.run_in_new_process(pathlib.Path(args.out), 16 if args.quick else args.layout_lanes)
    if args.kernels is not None:
        from carx_jax import bench_kernels

        bench_kernels.enable_kernel_events()  # before JAX starts its backend, as the device count
    split_host_devices()  # as the carx-jax command does (before JAX starts its backend)
    if args.kernels is not None:
        names = bench._names(args.kernels)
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

        names = preset_names() if args.conditions in ("all", "none") else bench._names(args.conditions)
        print(f"carx-jax-bench --only-conditions on {jax.devices()[0]} ({os.cpu_count()} cores)", flush=True)
        rows = bench.time_conditions(names, 500 if args.quick else args.condition_episodes,
                                     **bench._survey(args.conditions in ("all", "none")))
        out = pathlib.Path(args.out)
        io.write_json(out / "conditions.json", json.loads(json.dumps(
            {"device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "jax": jax.__version__,
             "conditions": rows})))
        print(f"wrote {out / 'conditions.json'}")
        return 0
    counts = [1, 100] if args.quick else [int(x) for x in args.episodes.split(",")]
    bench.full(pathlib.Path(args.out), counts, args.quick, args.numpy_episodes, args.conditions,
               args.condition_episodes, args.memory_episodes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
