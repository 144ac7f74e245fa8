"""``carx-jax-bench --kernels``: the HLO metadata read back to source lines, the exclusive kernel times,
and one traced run end to end (in a new process: XLA reports kernels only with a flag set before the
backend starts)."""

import json
import os
import subprocess
import sys

import pytest

from carx_jax import bench, bench_kernels

# A module's text as XLA prints it (jax 0.10): the stack-frame tables, then the instructions.
HLO = """HloModule jit_run, is_scheduled=true, entry_computation_layout={(f64[4]{0})->f64[4]{0}}

FileNames
1 "/home/u/proj/run.py"
2 "/site/carx_jax/agent/efe.py"
3 "/site/carx_jax/engine/program.py"

FunctionNames
1 "<module>"
2 "lowest_index_min"
3 "act"
4 "_run_fn.<locals>.run"

FileLocations
1 {file_name_id=1 function_name_id=1 line=3 end_line=3 column=1 end_column=1}
2 {file_name_id=3 function_name_id=4 line=90 end_line=90 column=2 end_column=2}
3 {file_name_id=2 function_name_id=3 line=433 end_line=433 column=5 end_column=5}
4 {file_name_id=2 function_name_id=2 line=205 end_line=205 column=9 end_column=9}

StackFrames
1 {file_location_id=1 parent_frame_id=1}
2 {file_location_id=2 parent_frame_id=1}
3 {file_location_id=3 parent_frame_id=2}
4 {file_location_id=4 parent_frame_id=3}

%c (q: f64[4]) -> f64[4] {
  %q = f64[4]{0} parameter(0)
  %log = f64[4]{0} log(%q), metadata={op_name="jit(run)/log" stack_frame_id=3}
  %log.1 = f64[4]{0} log(%log), metadata={op_name="jit(run)/log" stack_frame_id=3}
  ROOT %r = f64[4]{0} add(%log.1, %q), metadata={op_name="jit(run)/add" stack_frame_id=4}
}

ENTRY %main (p: f64[4]) -> f64[4] {
  %p = f64[4]{0} parameter(0)
  %select_reduce_fusion = f64[4]{0} fusion(%p), kind=kLoop, calls=%c, metadata={op_name="jit(run)/reduce" stack_frame_id=4}
  ROOT %copy.3 = f64[4]{0} copy(%select_reduce_fusion), metadata={op_name="jit(run)/copy" stack_frame_id=2}
}
"""


def test_hlo_metadata_names_the_package_lines_behind_each_kernel():
    found = bench_kernels.hlo_sources(HLO)
    assert found["select_reduce_fusion"] == {
        "op_name": "jit(run)/reduce",
        "source": ["agent/efe.py:205 lowest_index_min", "agent/efe.py:433 act", "engine/program.py:90 run"],
        "also": ["agent/efe.py:433 act"],  # the two logs fused into it; the root's own line is not repeated
        "costly": {"log": 8},  # two logs of 4 elements each
    }
    assert found["copy.3"]["source"] == ["engine/program.py:90 run"]  # the user's script is not the package's
    assert found["copy.3"]["also"] == [] and found["copy.3"]["costly"] == {}  # not a fusion
    assert "p" not in found  # no metadata: nothing to say


def test_a_kernels_time_excludes_the_kernels_nested_in_it():
    events = [(0, 100, "while"), (10, 30, "a"), (40, 70, "b"), (50, 60, "c"), (120, 130, "a")]
    excl, calls = bench_kernels.exclusive_times(events)
    assert dict(excl) == {"while": 50, "a": 30, "b": 20, "c": 10}
    assert dict(calls) == {"while": 1, "a": 2, "b": 1, "c": 1}
    assert sum(excl.values()) == 100 + 10  # every nanosecond counted once


def test_the_trace_flag_is_added_once(monkeypatch):
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    bench_kernels.enable_kernel_events(env)
    bench_kernels.enable_kernel_events(env)
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2", bench_kernels.TRACE_FLAG]


def test_profiling_without_kernel_events_says_how_to_get_them(monkeypatch):
    """This process's backend started without the flag: a trace would hold no kernels, so say so."""
    import jax

    if jax.default_backend() != "cpu":
        pytest.skip("the flag is XLA's CPU runtime's")
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "").replace(bench_kernels.TRACE_FLAG, ""))
    with pytest.raises(RuntimeError, match="xla_cpu_enable_xprof_traceme"):
        bench_kernels.profile(bench._cfg(8))


@pytest.mark.parametrize("value", ["", ",", "nosuch"])
def test_kernels_needs_known_presets(value, monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # restored after the test
    with pytest.raises(SystemExit) as err:
        bench.main(["--kernels", value, "--out", str(tmp_path)])
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert "--kernels" in message and ("nosuch" in message if value == "nosuch" else "at least one" in message)
    assert not list(tmp_path.iterdir())  # nothing written


@pytest.mark.slow
def test_kernels_mode_ranks_a_warm_runs_kernels(tmp_path):
    out = subprocess.run([sys.executable, "-m", "carx_jax.bench", "--kernels", "lqg", "--kernel-episodes", "64",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads((tmp_path / "kernels.json").read_text())
    prof = report["conditions"]["lqg"]
    assert prof["episodes"] == 64 and prof["chunks"] == 1 and prof["devices"] >= 1
    rows = prof["top"]
    assert len(rows) == 40 and all(r["ms_per_chunk"] >= 0 for r in rows)
    assert prof["rest"]["kernels"] == prof["kernels"] - 40
    # control flow under 1% is left out
    assert sum(r["share"] for r in rows) + prof["rest"]["share"] == pytest.approx(1.0, abs=0.02)
    assert [r["ms_per_chunk"] for r in rows] == sorted((r["ms_per_chunk"] for r in rows), reverse=True)
    # the plant's and the controller's kernels are traced to their modules
    sources = " ".join(s for r in rows for s in r["source"])
    assert "plants/msd.py" in sources and "controllers/lqg.py" in sources and "engine/tally.py" in sources
    # the noise's normal transform: a log1p and a square root per number drawn (91 x 2 per episode; a call
    # runs on one device's share of the 64)
    noise = [r for r in rows if r["module"] == "jit_noise" and r["costly_per_call"].get("log-plus-one")]
    assert noise and noise[0]["costly_per_call"]["log-plus-one"] >= 91 * 2 * 64 // prof["devices"]
    assert noise[0]["costly_per_call"]["sqrt"] == noise[0]["costly_per_call"]["log-plus-one"]
    per_call_ns = noise[0]["ms_per_chunk"] * 1e6 / noise[0]["calls_per_chunk"]
    assert noise[0]["ns_per_costly"] == pytest.approx(per_call_ns / sum(noise[0]["costly_per_call"].values()))
    assert "lqg:" in out.stdout and "ms/chunk" in out.stdout
