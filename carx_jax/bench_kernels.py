"""``carx-jax-bench --kernels NAMES``: where a warm run's time goes, kernel by kernel.

For each named condition preset, a warm :func:`carx_jax.montecarlo.run` is traced with
:func:`jax.profiler.trace`, and every kernel XLA ran (each fusion, copy, collective; a
``while`` loop counts only its own time, not its body's) is summed over its calls and the
devices. Each kernel is then traced back, through the compiled program's HLO metadata, to
the lines of ``carx_jax`` that produced it (the innermost first), so that a row reads, say,
``select_reduce_fusion  26.3 ms/chunk  17%  efe.py:202 pick < efe.py:206 lowest_index_min``.
A fusion's own metadata is that of its root operation; the lines behind the operations
fused into it are listed after it (``fused in:``, the most frequent first), and so are the
elements of costly functions (:data:`COSTLY`: logarithms, exponentials, roots, divisions)
it computes per call, which on the CPU are mostly a library call each.

XLA's CPU runtime reports kernels to the profiler only with
``--xla_cpu_enable_xprof_traceme=true`` in ``XLA_FLAGS`` before the backend starts:
:func:`enable_kernel_events` adds it (the bench's ``main`` calls it before anything else).
Tracing adds a few microseconds per kernel, so the times are for comparing kernels with
each other, not for throughput (the other modes of the bench measure that, untraced).

Writes ``kernels.json`` into ``--out``: per condition, the traced wall time, the chunk
count and the kernel rows.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import math
import os
import pathlib
import re
import tempfile
import time

TRACE_FLAG = "--xla_cpu_enable_xprof_traceme=true"
#: the HLO functions that cost far more than a multiply-add (on the CPU, mostly library calls per element)
COSTLY = ("log", "log-plus-one", "exponential", "exponential-minus-one", "sqrt", "rsqrt", "cbrt", "divide",
          "power", "tanh", "logistic", "erf", "sine", "cosine", "tan", "atan2")
_CONTROL_FLOW = ("while", "conditional", "call")  # their events enclose their bodies' kernels


def enable_kernel_events(env=os.environ) -> None:
    """Add :data:`TRACE_FLAG` to ``XLA_FLAGS`` (before JAX starts its backend)."""
    flags = env.get("XLA_FLAGS", "")
    if TRACE_FLAG not in flags.split():
        env["XLA_FLAGS"] = (flags + " " + TRACE_FLAG).strip()


# --------------------------------------------------------------------------- HLO metadata -> source


def hlo_sources(text: str, package: str = "carx_jax") -> dict[str, dict]:
    """Per instruction name of one compiled module's HLO text: its JAX operation name and the
    stack of source lines inside ``package`` that produced it (innermost first, as
    ``file.py:line function``)."""
    names = {"FileNames": {}, "FunctionNames": {}}
    locations, frames = {}, {}
    section = None
    for line in text.splitlines():
        head = line.strip()
        if head in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section = head
            continue
        if section and not head:
            section = None
            continue
        if section in names:
            key, _, value = head.partition(" ")
            names[section][int(key)] = value.strip().strip('"')
        elif section == "FileLocations":
            key, _, rest = head.partition(" ")
            fields = dict(re.findall(r"(\w+)=(-?\d+)", rest))
            locations[int(key)] = (int(fields["file_name_id"]), int(fields["function_name_id"]), int(fields["line"]))
        elif section == "StackFrames":
            key, _, rest = head.partition(" ")
            fields = dict(re.findall(r"(\w+)=(-?\d+)", rest))
            frames[int(key)] = (int(fields["file_location_id"]), int(fields["parent_frame_id"]))

    def stack(frame_id: int) -> list[str]:
        out, seen = [], set()
        while frame_id in frames and frame_id not in seen:
            seen.add(frame_id)
            loc, parent = frames[frame_id]
            if loc in locations:
                file_id, func_id, lineno = locations[loc]
                path = names["FileNames"].get(file_id, "?")
                if f"/{package}/" in path or path.startswith(f"{package}/"):
                    rel = path.split(f"/{package}/", 1)[-1]
                    where = f"{rel}:{lineno} {names['FunctionNames'].get(func_id, '?').split('.<locals>.')[-1]}"
                    if not out or out[-1] != where:
                        out.append(where)
            frame_id = parent
        return out

    # the lines behind the operations inside each fused computation (a fusion's own metadata is its root's),
    # and how many elements of costly functions each computes per call
    inside: dict = {}
    costly: dict = {}
    current = None
    for line in text.splitlines():
        head = re.match(r"^%([\w.\-]+) \(", line)
        if head:
            current = inside.setdefault(head.group(1), collections.Counter())
            counts = costly.setdefault(head.group(1), collections.Counter())
        elif line.startswith("}"):
            current = None
        elif current is not None:
            frame = re.search(r"stack_frame_id=(\d+)", line)
            where = stack(int(frame.group(1))) if frame else []
            if where:
                current[where[0]] += 1
            op = re.match(r"^\s*(?:ROOT )?%[\w.\-]+ = \w+\[([\d,]*)\]\S* ([a-z\-]+)\(", line)
            if op and op.group(2) in COSTLY:
                counts[op.group(2)] += math.prod(int(d) for d in op.group(1).split(",") if d)

    found = {}
    for m in re.finditer(r"^\s*(?:ROOT )?%([\w.\-]+) = .*?metadata=\{([^}]*)\}", text, re.MULTILINE):
        meta = m.group(2)
        op = re.search(r'op_name="([^"]*)"', meta)
        frame = re.search(r"stack_frame_id=(\d+)", meta)
        source = stack(int(frame.group(1))) if frame else []
        called = re.search(r"calls=%([\w.\-]+)", m.group(0))
        lines = inside.get(called.group(1), collections.Counter()) if called else collections.Counter()
        found[m.group(1)] = {"op_name": op.group(1) if op else "", "source": source,
                             "also": [w for w, _ in lines.most_common() if not source or w != source[0]][:3],
                             "costly": dict(costly.get(called.group(1), {})) if called else {}}
    return found


# --------------------------------------------------------------------------- the trace


def exclusive_times(events) -> tuple[dict, dict]:
    """(exclusive time, calls) per key from one thread's events ``(start, end, key)``: each event's
    duration minus that of the events nested in it (a loop's body is counted in its own kernels)."""
    excl: dict = collections.Counter()
    calls: dict = collections.Counter()
    stack: list = []  # [end, key, time of the children, duration]

    def close(frame):
        excl[frame[1]] += frame[3] - frame[2]

    for start, end, key in sorted(events, key=lambda e: (e[0], -e[1])):
        while stack and stack[-1][0] <= start:
            close(stack.pop())
        if stack:
            stack[-1][2] += end - start
        stack.append([end, key, 0, end - start])
        calls[key] += 1
    for frame in stack:
        close(frame)
    return excl, calls


def kernel_times(xplane: str) -> tuple[dict, dict]:
    """(exclusive nanoseconds, calls) per (module, kernel) over every thread of one trace file."""
    from jax.profiler import ProfileData

    excl: dict = collections.Counter()
    calls: dict = collections.Counter()
    for plane in ProfileData.from_file(xplane).planes:
        for line in plane.lines:
            events = []
            for ev in line.events:
                stats = dict(ev.stats)
                if "hlo_op" in stats:
                    events.append((ev.start_ns, ev.start_ns + ev.duration_ns,
                                   (stats.get("hlo_module", "?"), stats["hlo_op"])))
            e, c = exclusive_times(events)
            excl.update(e)
            calls.update(c)
    return excl, calls


def profile(cfg, top: int = 40) -> dict:
    """Trace one warm run of ``cfg`` (after a first, compiling one) and rank its kernels: the ``top``
    ones row by row, the rest summed."""
    import jax

    from carx_jax import montecarlo
    from carx_jax.engine import budget, program

    if jax.default_backend() == "cpu" and TRACE_FLAG not in os.environ.get("XLA_FLAGS", "").split():
        raise RuntimeError(f"XLA's CPU runtime reports its kernels only with {TRACE_FLAG} in XLA_FLAGS before JAX "
                           "starts its backend: call bench_kernels.enable_kernel_events() first, or run "
                           "carx-jax-bench --kernels")
    program.clear_compiled()
    montecarlo.run(cfg)  # compiles
    sources: dict = {}
    for progs in program.compiled_programs():
        for fn in (progs.prepare, progs.noise, *progs.runs, *progs.folds):
            text = fn.as_text()
            module = re.match(r"HloModule (\S+?),", text)
            for op, info in hlo_sources(text).items():
                sources.setdefault((module.group(1) if module else "?", op), info)
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        with jax.profiler.trace(folder):
            montecarlo.run(cfg)
        wall = time.perf_counter() - start
        traces = glob.glob(os.path.join(folder, "**", "*.xplane.pb"), recursive=True)
        if not traces:
            raise RuntimeError("jax.profiler.trace wrote no trace file")
        excl, calls = kernel_times(traces[0])
    size, _ = budget.chunk_sizes(cfg.chunk_episodes, cfg.episodes, len(jax.devices()))
    chunks = -(-cfg.episodes // size)
    total = sum(excl.values())
    rows = []
    for (module, op), ns in excl.most_common():
        if op.split(".")[0] in _CONTROL_FLOW and ns < 0.01 * total:
            continue
        info = sources.get((module, op), {"op_name": "", "source": [], "also": [], "costly": {}})
        rows.append({"kernel": op, "module": module, "ms_per_chunk": ns / 1e6 / chunks,
                     "calls_per_chunk": calls[(module, op)] / chunks, "share": ns / total if total else math.nan,
                     "op_name": info["op_name"], "source": info["source"][:3], "also": info["also"],
                     "costly_per_call": info["costly"],
                     # the kernel's time over its costly elements: an upper bound of what each costs
                     "ns_per_costly": ns / calls[(module, op)] / sum(info["costly"].values()) if info["costly"] else None})
    rest = rows[top:]
    return {"conditions": [c.name for c in cfg.conditions], "episodes": cfg.episodes, "chunk_episodes": size,
            "chunks": chunks, "devices": len(jax.devices()), "traced_wall_s": wall,
            "kernel_ms_per_chunk": total / 1e6 / chunks, "kernels": len(rows), "top": rows[:top],
            "rest": {"kernels": len(rest), "ms_per_chunk": sum(r["ms_per_chunk"] for r in rest),
                     "share": sum(r["share"] for r in rest)}}


def print_profile(name: str, prof: dict, rows: int = 15) -> None:
    print(f"  {name}: {prof['episodes']} episodes in {prof['chunks']} chunks of {prof['chunk_episodes']}, "
          f"{prof['devices']} devices, traced {prof['traced_wall_s']:.2f} s; kernels "
          f"{prof['kernel_ms_per_chunk']:.1f} ms per chunk (all devices), {prof['kernels']} kernels", flush=True)
    print(f"    {'kernel':34s} {'ms/chunk':>9s} {'share':>6s} {'calls':>7s}  source (innermost first)")
    for r in prof["top"][:rows]:
        src = " < ".join(r["source"][:2]) or r["op_name"].rsplit("/", 1)[-1]
        if r["also"]:
            src += " (fused in: " + ", ".join(r["also"][:2]) + ")"
        if r["costly_per_call"]:
            costly = ", ".join(f"{n} {f}" for f, n in sorted(r["costly_per_call"].items(), key=lambda x: -x[1]))
            src += f" [{costly} per call: at most {r['ns_per_costly']:.1f} ns each]"
        print(f"    {r['kernel'][:34]:34s} {r['ms_per_chunk']:9.2f} {100 * r['share']:5.1f}% {r['calls_per_chunk']:7.0f}  "
              f"{src}", flush=True)


def run(names: list[str], episodes: int, out: pathlib.Path, top: int = 40) -> dict:
    """Profile each named preset alone (``episodes`` each) and write ``kernels.json``.

    Raises:
      carx_jax.checks.ConfigError: a name is not a condition preset (checked for every name
        before anything runs).
    """
    import jax

    from carx_jax import bench, io

    cfgs = {}
    for entry in names:
        name, chunk = bench._condition_entry(entry)  # name@N: chunks of N
        cfgs[entry] = dataclasses.replace(bench._cfg(episodes, chunk=chunk), conditions=(name,))

    report = {"device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "jax": jax.__version__,
              "note": "traced times (a few microseconds more per kernel than untraced); compare kernels, "
                      "not throughput", "conditions": {}}
    print(f"carx-jax-bench --kernels on {report['device']} ({os.cpu_count()} cores)", flush=True)
    for entry, cfg in cfgs.items():
        prof = profile(cfg, top)
        print_profile(entry, prof)
        report["conditions"][entry] = prof
    io.write_json(out / "kernels.json", report)
    print(f"wrote {out / 'kernels.json'}")
    return report


__all__ = ["TRACE_FLAG", "enable_kernel_events", "hlo_sources", "exclusive_times", "kernel_times", "profile", "run"]
