"""``carx-jax-bench --gpu-report``: the engine's throughput on an accelerator against the chunk size.

On a machine with a GPU, each case below runs with ``mc.chunk_size`` = ``episodes`` (one chunk per
condition, so the chunk size is the batch the device sees) at chunk sizes from 10^3 to 10^6
episodes: a first call (compilation included), then the best of a few warm calls. Each row holds
the warm episodes/s, the first call's seconds and the device's peak memory so far where the backend
reports it (each case runs its sizes from the smallest, so a case's largest row shows its own peak
unless an earlier case's was larger). A case stops growing once a warm call takes more than
``max_s`` seconds (the rest of its sizes are listed as skipped, with why), so the report fits one
command of a lent machine.
``gpu.json`` is rewritten after every row: a run cut off keeps what it measured.

The cases: the paper's experiment (one-step agents, the default config) and issue 10's planning
case (H = 5, projected Newton, Jacobi x 3) at smaller sizes. The same code runs on a CPU with
``allow_cpu`` (``--allow-cpu``), to check the script; its figures then say ``cpu`` and go to
``gpu_report_cpu.json``, never over a GPU's ``gpu.json``.
"""

from __future__ import annotations

import json
import pathlib
import time

import jax

from carx_jax import io

#: chunk sizes (episodes per condition, one chunk each) of the paper's experiment
SIZES = (1_000, 10_000, 100_000, 1_000_000)
#: chunk sizes of the planning case (H = 5 costs some 1 000 times a one-step agent's step)
PLANNING_SIZES = (1_000, 10_000, 100_000)
#: (label, overrides, which size list)
CASES = (
    ("paper (H = 1, stationary, 90 steps)", [], "paper"),
    ("H = 5, newton, jacobi x 3", ["agent.optimizer=newton", "agent.horizon=5"], "planning"),
)
MAX_S = 60.0  # a case stops growing after a warm call longer than this
BEST_OF = 3


class NoGPU(Exception):
    """No accelerator here, and the run was not asked for on the CPU."""


def parse_sizes(text: str, flag: str) -> tuple[int, ...]:
    """Comma-separated integers >= 1, or ``none`` (the case is not run). ValueError names the flag."""
    if text.strip().lower() == "none":
        return ()
    sizes = []
    for part in text.split(","):
        try:
            n = int(part)
        except ValueError:
            n = 0
        if n < 1 or str(n) != part.strip():
            raise ValueError(f"{flag}: {part.strip()!r} is not an integer >= 1 (give sizes like 1000,10000 or none)")
        sizes.append(n)
    return tuple(sizes)


def backend() -> str:
    return jax.default_backend()


def file_name() -> str:
    """``gpu.json`` on an accelerator; a CPU check writes ``gpu_report_cpu.json``, so it never
    overwrites a GPU's figures."""
    return "gpu_report_cpu.json" if backend() == "cpu" else "gpu.json"


def _peak_bytes() -> int | None:
    """The first device's peak memory in use since the process started, where the backend keeps it (GPUs
    do; the CPU does not). It cannot be reset: a row's figure is its own peak or an earlier row's."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - a backend without statistics
        return None
    return None if not stats else stats.get("peak_bytes_in_use")


def _config(overrides: list[str], chunk: int):
    """The case's config as the other benchmarks compose it, in one chunk of ``chunk`` episodes."""
    from carx_jax.bench_variants import _config as composed

    return composed(list(overrides) + [f"mc.chunk_size={chunk}"], chunk)


def _report(rows: list[dict], sizes: dict[str, tuple[int, ...]], max_s: float) -> dict:
    from carx_jax.bench_variants import _machine

    return {**_machine(), "backend": backend(), "device_kind": getattr(jax.devices()[0], "device_kind", None),
            "max_s": max_s, "sizes": {k: list(v) for k, v in sizes.items()}, "rows": rows}


def run(out: pathlib.Path, sizes: dict[str, tuple[int, ...]], max_s: float = MAX_S, allow_cpu: bool = False,
        best_of: int = BEST_OF) -> dict:
    """Time every case at its sizes (``sizes``: "paper" and "planning" lists) and write ``out/gpu.json``.

    Raises :class:`NoGPU` before anything runs where JAX's backend is the CPU and ``allow_cpu`` is off.
    Every config is composed (and checked) before the first timing."""
    from carx_jax.bench import first_and_warm

    if backend() == "cpu" and not allow_cpu:
        raise NoGPU(f"no GPU here: JAX's default backend is {backend()!r} ({jax.devices()[0]}); run it on a "
                    "machine with a GPU, or add --allow-cpu to check the script on this CPU")
    plan = [(label, over, n, _config(over, n)) for label, over, kind in CASES for n in sizes[kind]]
    print(f"carx-jax-bench --gpu-report on {jax.devices()[0]} ({backend()}, {len(jax.devices())} device(s)): "
          f"{len(plan)} runs, one chunk each", flush=True)
    rows: list[dict] = []
    stopped: dict[str, str] = {}
    path = out / file_name()
    for label, over, n, cfg in plan:
        if label in stopped:
            rows.append({"case": label, "overrides": over, "chunk_episodes": n, "skipped": stopped[label]})
            print(f"  {label}, chunk {n:>9,}: skipped ({stopped[label]})", flush=True)
        else:
            t0 = time.perf_counter()
            first, warm = first_and_warm(cfg, best_of=best_of, quick_s=max_s)
            total = n * len(cfg.conditions)
            row = {"case": label, "overrides": over, "conditions": list(cfg.condition_names), "steps": cfg.steps,
                   "chunk_episodes": n, "episodes": total, "first_call_s": first, "warm_s": warm,
                   "episodes_per_s": total / warm, "episode_steps_per_s": total * cfg.steps / warm,
                   "peak_bytes_so_far": _peak_bytes(), "wall_s": time.perf_counter() - t0}
            rows.append(row)
            peak = row["peak_bytes_so_far"]
            peak = "" if peak is None else f", peak so far {peak / 2**30:.2f} GiB"
            print(f"  {label}, chunk {n:>9,}: first call {first:7.2f} s, warm {warm:7.3f} s, "
                  f"{row['episodes_per_s']:12,.0f} episodes/s{peak}", flush=True)
            if warm > max_s:
                stopped[label] = f"the chunk of {n} took {warm:.3g} s warm, over --gpu-max-s {max_s:g}"
        io.write_json(path, json.loads(json.dumps(_report(rows, sizes, max_s))))  # a cut-off run keeps its rows
    report = _report(rows, sizes, max_s)
    io.write_json(path, json.loads(json.dumps(report)))
    print(f"wrote {path}")
    return report


__all__ = ["SIZES", "PLANNING_SIZES", "CASES", "MAX_S", "NoGPU", "parse_sizes", "file_name", "run"]
