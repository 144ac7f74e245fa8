"""Bad input: a table of bad configurations, each through load_config and through the real CLI.

Every row must give a ConfigError naming the field, the value and what is allowed;
the CLI must exit with status 2 and print exactly that one line, no traceback,
compile nothing (JAX_LOG_COMPILES=1) and leave no folder behind that
carx-jax-report could take for a result. A sweep with one bad job: the other jobs
complete, the bad one leaves error.json, the command names it and exits 1, and the
report lists it beside the aggregated good jobs. The subprocesses all run up
front, two at a time, in one module fixture; the tests then read their results.
"""

import concurrent.futures
import csv
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from carx_jax import ConfigError, load_config, report
from carx_jax.config import to_dict

# (overrides, field, value as the message shows it, part of what is allowed)
BAD = [
    # wrong types
    (["plant.dt=fast"], "plant.dt", "'fast'", "must be a number"),
    (["steps=2.5"], "steps", "2.5", "must be an integer"),
    (["plant.dt=[0.01]"], "plant.dt", "[0.01]", "must be a number"),
    (["plant.mass=1.0"], "plant.mass", "1.0", "must be a list of float"),
    (["agent.coupled=maybe"], "agent.coupled", "'maybe'", "must be true or false"),
    (["agent.efe_terms=1"], "agent.efe_terms", "1", "must be a mapping of keys to values"),
    (["plant.dt=nan"], "plant.dt", "nan", "must be a finite number"),
    # variances and prior parameters
    (["plant.obs_noise_var=-1e-5"], "plant.obs_noise_var", "-1e-05", "must be >= 0"),
    (["agent.goal_var=[1.0,0.0]"], "agent.goal_var[1]", "0.0", "must be > 0"),
    (["agent.alpha0=0.5"], "agent.alpha0", "0.5", "must be > 1"),
    (["agent.beta0=0"], "agent.beta0", "0.0", "must be > 0"),
    (["agent.lambda0=-1.0"], "agent.lambda0", "-1.0", "must be > 0"),
    (["agent.eta=-1e-3"], "agent.eta", "-0.001", "must be >= 0"),
    # plant and run sizes
    (["plant.mass=[1.0,-2.0]"], "plant.mass[1]", "-2.0", "must be > 0"),
    (["plant.mass=[]"], "plant.mass", "[]", "must be a non-empty list"),
    (["plant.dt=0"], "plant.dt", "0.0", "must be > 0"),
    (["plant.substeps=0"], "plant.substeps", "0", "must be an integer >= 1"),
    (["steps=0"], "steps", "0", "must be an integer >= 1"),
    (["episodes=-5"], "episodes", "-5", "must be an integer >= 1"),
    (["mc.chunk_size=0"], "mc.chunk_size", "0", "must be an integer >= 1"),
    (["mc.chunk_size=big"], "mc.chunk_size", "'big'", "must be auto or an integer >= 1"),
    (["mc.chunk_size=2.5"], "mc.chunk_size", "2.5", "must be an integer or a string"),
    (["mc.keep_trajectories=-1"], "mc.keep_trajectories", "-1", "must be an integer >= 0"),
    (["seed=-1"], "seed", "-1", "must be an integer >= 0 and <= 4294967295"),
    (["seed=4294967296"], "seed", "4294967296", "must be an integer >= 0 and <= 4294967295"),
    (["plant.u_min=1.0", "plant.u_max=1.0"], "plant.u_min", "1.0", "must be < plant.u_max (1.0)"),
    (["agent.n_grid=1"], "agent.n_grid", "1", "must be an integer >= 2"),
    (["stats.settle_tol=0"], "stats.settle_tol", "0.0", "must be > 0"),
    (["output.figure_episode=20"], "output.figure_episode", "20", "must be < episodes (10000) and < mc.keep_trajectories (16)"),
    (["agent.efe_terms.goal=false", "agent.efe_terms.variance=false", "agent.efe_terms.info_gain=false",
      "agent.efe_terms.control_prior=false"], "agent.efe_terms",
     "{'goal': False, 'variance': False, 'info_gain': False, 'control_prior': False}", "at least one term"),
    # memory lengths
    (["agent.memory_y=-1"], "agent.memory_y", "-1", "must be an integer >= 0"),
    (["agent.memory_other_y=-2"], "agent.memory_other_y", "-2", "must be an integer >= 0"),
    (["agent.memory_y=0", "agent.memory_u=0", "agent.memory_other_y=0"], "agent.memory_u", "0", "must be an integer >= 1"),
    (["agent.memory_other_u=-1"], "agent.memory_other_u", "-1", "must be an integer >= 0"),
    # coupling topology and motors
    (["agent.coupling=ring"], "agent.coupling", "'ring'", "full, neighbours, none"),
    (["plant.actuated=[true]"], "plant.actuated", "[True]", "one entry per mass (2, like plant.mass), or []"),
    (["plant.actuated=[false,false]"], "plant.actuated", "[False, False]", "at least one mass a motor"),
    # per-mass and per-agent lists of the wrong length
    (["plant.stiffness=[1.0]"], "plant.stiffness", "[1.0]", "must have one entry per mass (2, like plant.mass)"),
    (["plant.init_velocity=[0.0,0.0,0.0]"], "plant.init_velocity", "[0.0, 0.0, 0.0]", "one entry per mass (2"),
    (["plant.mass=[1.0,1.0,1.0]"], "plant.damping", "[0.1, 0.1]", "must have one entry per mass (3, like plant.mass)"),
    (["agent.goal_mean=[1.0,2.0,3.0]"], "agent.goal_mean", "[1.0, 2.0, 3.0]", "must have one entry per agent (2"),
    (["agent.goal_var=[1.0]"], "agent.goal_var", "[1.0]", "must have one entry per agent (2"),
    # unknown keys, top level and nested
    (["nokey=1"], "nokey", "1", "unknown key; allowed keys: seed, episodes, steps"),
    (["+agent.colour=red"], "agent.colour", "'red'", "unknown key; allowed keys in agent: coupled, coupling, efe_form"),
    (["mc.chunk=100"], "mc.chunk", "100", "unknown key; allowed keys in mc: chunk_size"),
    (["agent.efe_terms.entropy=true"], "agent.efe_terms.entropy", "True", "allowed keys in agent.efe_terms: goal"),
    # unknown names and presets
    (["plant.integrator=rk4"], "plant.integrator", "'rk4'", "must be one of verlet, exact, legacy"),
    (["plant.name=pendulum"], "plant.name", "'pendulum'", "must be one of msd_chain"),
    (["plant=pendulum"], "plant", "'pendulum'", "must be one of acrobot, double_pendulum, msd, pendubot"),
    (["experiment=paper"], "experiment", "'paper'", "must be one of acrobot, acrobot_team, baselines, baselines_chain3, baselines_published, chain_n2, "
     "chain_n3, chain_n4, chain_n6, chain_n8, double_pendulum, double_pendulum_swing_up, published_code, quantisation"),
    (["sweep=noise"], "sweep", "'noise'", "add it with +sweep=noise"),
    (["dtype=float16"], "dtype", "'float16'", "must be one of float64, float32"),
    (["agent.grid_search=random"], "agent.grid_search", "'random'", "must be one of full, stationary"),
    (["agent.efe_form=new"], "agent.efe_form", "'new'", "must be one of paper, legacy"),
    (["conditions=[coupled,mixed]"], "conditions[1]", "'mixed'", "uncoupled, zero (the presets in configs/condition/)"),
    (["conditions=[coupled,coupled]"], "conditions", "['coupled', 'coupled']", "must not repeat a condition"),
    (["mc.progress=loud"], "mc.progress", "'loud'", "must be one of auto, bar, log, off"),
    # conditions, controllers, the plant's inputs and outputs
    (["conditions=[zero,zero]"], "conditions", "['zero', 'zero']", "must not repeat a condition"),
    (["stats.reference=zero"], "stats.reference", "'zero'", "must be one of the conditions: coupled, uncoupled"),
    (["conditions=[{name:x,controller:pd}]"], "controller (condition x)", "'pd'",
     "must be one of arx_efe, zero, constant, pid, lqg, mpc"),
    (["conditions=[{name:x,controller:arx_efe,settings:{eta:-1.0}}]"], "agent.eta (condition x)", "-1.0",
     "must be >= 0"),
    (["conditions=[coupled,constant]", "plant.mass=[1.0]", "plant.damping=[0.1]", "plant.stiffness=[1.0]",
      "plant.init_position=[0.0]", "plant.init_velocity=[0.0]", "agent.goal_mean=[1.0]", "agent.goal_var=[1.0]"],
     "condition constant.u", "[0.0, 1.0]", "must have one entry per plant input (1: force 1) or a single value"),
    # PID gains: finite, >= 0, one per output or one for all
    (["conditions=[{name:p,controller:pid,settings:{kp:[nan]}}]"], "kp[0] (condition p)", "nan",
     "must be a finite number"),
    (["conditions=[{name:p,controller:pid,settings:{ki:[0.1,inf]}}]"], "ki[1] (condition p)", "inf",
     "must be a finite number"),
    (["conditions=[{name:p,controller:pid,settings:{kd:[0.1,-1.0]}}]"], "kd[1] (condition p)", "-1.0", "must be >= 0"),
    (["conditions=[{name:p,controller:pid,settings:{ki:[0.1,0.2,0.3]}}]"], "condition p.ki", "[0.1, 0.2, 0.3]",
     "must have one entry per plant output (2) or a single value"),
    (["plant.process_noise_var=-0.1"], "plant.process_noise_var", "-0.1", "must be >= 0"),
    # the lqg section (the known-model baseline's weights and filter noise)
    (["lqg.q=-1"], "lqg.q", "-1.0", "must be >= 0"),
    (["lqg.r=0"], "lqg.r", "0.0", "must be > 0"),
    (["lqg.process_var=-1"], "lqg.process_var", "-1.0", "must be >= 0"),
    # the mpc section (the horizon and the weights of the constrained known-model baseline)
    (["mpc.horizon=0"], "mpc.horizon", "0", "must be an integer >= 1"),
    (["mpc.r=0"], "mpc.r", "0.0", "must be > 0"),
    (["output.figure_format=jpg"], "output.figure_format", "'jpg'", "must be one of png, pdf, svg"),
    # syntax
    (["agent.eta=1.0,-1.0"], "agent.eta", "'1.0,-1.0'", "to sweep over values, run with -m"),
    (["plant.mass=[1.0,"], "override", "'plant.mass=[1.0,'", "is not a valid Hydra override"),
]
IDS = [" ".join(row[0]) for row in BAD]
TRACE_MARKS = ("Compiling", "Finished tracing", "Finished jaxpr")

SWEEP_COMMON = ["episodes=8", "steps=4", "agent.n_grid=11", "mc.keep_trajectories=1", "output.figures=false",
                "mc.compile_cache=off", "mc.progress=off"]
SWEEP_ETA = ("1.0", "-1.0", "2.0")


def cli(tmp, *args, cwd=None):
    """argv and cwd of one `python -m carx_jax.cli` run."""
    return [sys.executable, "-m", "carx_jax.cli", *args], str(cwd or tmp)


def _run(argv_cwd):
    argv, cwd = argv_cwd
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    env["JAX_LOG_COMPILES"] = "1"
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def _eta_preset(folder, name, values):
    (folder / "sweep").mkdir(parents=True, exist_ok=True)
    (folder / "sweep" / f"{name}.yaml").write_text(textwrap.dedent(f"""\
        # @package _global_
        hydra:
          sweeper:
            params:
              agent.eta: {values}
        """))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Every subprocess of this file, two at a time: name -> (CompletedProcess, its folder)."""
    root = tmp_path_factory.mktemp("bad_input")
    jobs = {}
    for i, (overrides, *_rest) in enumerate(BAD):
        d = root / f"row{i:02d}"
        d.mkdir()
        jobs[f"row{i}"] = (cli(d, f"hydra.run.dir={d / 'run'}", *overrides), d)
    d = root / "sweep"
    d.mkdir()
    jobs["sweep"] = (cli(d, "-m", f"agent.eta={','.join(SWEEP_ETA)}", *SWEEP_COMMON,
                         f"hydra.sweep.dir={d / 'multi'}"), d)
    d = root / "vec"
    _eta_preset(d / "confs", "bad_eta", ",".join(SWEEP_ETA))
    _eta_preset(d / "confs", "good_eta", "1.0,2.0")
    search = f"hydra.searchpath=[file://{d / 'confs'}]"
    jobs["vec_bad"] = (cli(d, "+sweep=bad_eta", search, "mc.vectorize_sweep=true", *SWEEP_COMMON,
                           f"hydra.run.dir={d / 'bad'}"), d)
    jobs["vec_good"] = (cli(d, "+sweep=good_eta", search, "mc.vectorize_sweep=true", *SWEEP_COMMON,
                            f"hydra.run.dir={d / 'good'}"), d)
    jobs["vec_shape"] = (cli(d, "+sweep=grid", "mc.vectorize_sweep=true", "episodes=4",
                             f"hydra.run.dir={d / 'grid'}"), d)
    jobs["vec_multirun"] = (cli(d, "-m", "+sweep=noise", "mc.vectorize_sweep=true", "episodes=4",
                                f"hydra.sweep.dir={d / 'vm'}"), d)
    # An existing run folder of another config: refused before Hydra rewrites its .hydra/ files.
    d = root / "mismatch"
    from carx_jax.montecarlo import fingerprint

    (d / "run" / ".hydra").mkdir(parents=True)
    (d / "run" / "mc_config.json").write_text(json.dumps(fingerprint(load_config(["steps=5"]))))
    (d / "run" / ".hydra" / "overrides.yaml").write_text("- steps=5\n")
    jobs["mismatch"] = (cli(d, f"hydra.run.dir={d / 'run'}", "steps=6"), d)
    # The same config, but one chunk computed by other engine code (the package edited since), or by this
    # engine on another device
    from carx_jax.engine import runfolder

    for name, record in [("stale", dict(engine_source="0" * 64)),
                         ("device", dict(engine_source=runfolder.engine_source(),
                                         engine_runtime=runfolder.engine_runtime(),
                                         engine_platform="gpu (NVIDIA H100 80GB HBM3)"))]:
        d = root / name
        (d / "run" / ".hydra").mkdir(parents=True)
        (d / "run" / "chunks").mkdir()
        (d / "run" / "mc_config.json").write_text(json.dumps(fingerprint(load_config(["steps=5"]))))
        (d / "run" / ".hydra" / "overrides.yaml").write_text("- steps=5\n")
        np.savez(d / "run" / "chunks" / "chunk_000000.npz", episodes=np.asarray([0, 10]),
                 **{k: np.asarray(v) for k, v in record.items()})
        jobs[name] = (cli(d, f"hydra.run.dir={d / 'run'}", "steps=5"), d)
    slow_first = sorted(jobs, key=lambda name: name.startswith("row"))  # the compiling runs do not trail
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        futures = {name: pool.submit(_run, jobs[name][0]) for name in slow_first}
        return {name: (futures[name].result(), jobs[name][1]) for name in jobs}


def one_error_line(out):
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, out.stderr
    return lines[0]


def assert_clean(out):
    text = out.stdout + out.stderr
    assert "Traceback" not in text, text
    for mark in TRACE_MARKS:
        assert mark not in text, text


def test_table_is_large_enough():
    assert len(BAD) >= 30
    assert len(set(IDS)) == len(IDS)


@pytest.mark.parametrize("overrides,field,value,allowed", BAD, ids=IDS)
def test_load_config_names_field_value_allowed(overrides, field, value, allowed):
    with pytest.raises(ConfigError) as info:
        load_config(overrides)
    err = info.value
    assert err.field == field
    assert str(err).startswith(f"{field} = {value}: "), str(err)
    assert allowed in err.allowed, err.allowed
    assert "\n" not in str(err)


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(BAD)), ids=IDS)
def test_cli_one_line_no_traceback_no_compile_no_folder(runs, index):
    overrides, field, value, allowed = BAD[index]
    out, folder = runs[f"row{index}"]
    assert out.returncode == 2, out.stderr
    line = one_error_line(out)
    assert line.startswith(f"carx-jax: error: {field} = {value}: "), line
    assert allowed in line, line
    with pytest.raises(ConfigError) as info:  # the same message as the Python API gives
        load_config(overrides)
    assert line == f"carx-jax: error: {info.value}"
    assert_clean(out)
    # Validation comes before Hydra makes the run folder: nothing for a report to find.
    assert not (folder / "run").exists()
    assert sorted(p.name for p in folder.iterdir()) == []
    assert report.main([str(folder), "--quiet"]) == 1  # "no jobs"


@pytest.mark.slow
def test_sweep_bad_job_fails_alone(runs):
    out, folder = runs["sweep"]
    multi = folder / "multi"
    text = out.stdout + out.stderr
    assert out.returncode == 1, out.stderr
    assert "Traceback" not in text
    assert "Compiling" in text  # positive control for the no-compile checks: JAX_LOG_COMPILES works here
    # The good jobs, before and after the bad one, completed and wrote their results.
    for job, eta in ((0, 1.0), (2, 2.0)):
        summary = json.loads((multi / str(job) / "summary.json").read_text())
        assert summary["config"]["agent"]["eta"] == eta
        assert {c["episodes"] for c in summary["conditions"].values()} == {8}
        assert (multi / str(job) / "run_info.json").is_file()
        assert not (multi / str(job) / "error.json").exists()
    # The bad job: a failure record, no result files.
    bad = multi / "1"
    record = json.loads((bad / "error.json").read_text())
    assert record["error"] == "agent.eta = -1.0: must be >= 0"
    assert (record["field"], record["value"], record["allowed"]) == ("agent.eta", -1.0, "must be >= 0")
    assert record["status"] == "failed" and record["job"] == 1 and record["type"] == "ConfigError"
    assert record["overrides"][0] == "agent.eta=-1.0"
    leftovers = {p.name for p in bad.iterdir()} - {".hydra", "carx-jax.log", "error.json"}
    assert leftovers == set()
    # stderr: the job's line when it failed, and at the end the list of failed jobs.
    errors = [line for line in out.stderr.splitlines() if "error" in line.lower()]
    assert any(line.startswith("carx-jax: error: job 1 (agent.eta=-1.0 ") and
               line.endswith("): agent.eta = -1.0: must be >= 0") for line in errors), out.stderr
    assert "carx-jax: error: 1 job of the sweep failed" in out.stderr
    assert out.stderr.rstrip().splitlines()[-1].startswith("  job 1 (agent.eta=-1.0 ")
    assert out.stderr.rstrip().endswith("agent.eta = -1.0: must be >= 0")


@pytest.mark.slow
def test_report_lists_the_failed_job_and_aggregates_the_good_ones(runs):
    _, folder = runs["sweep"]
    multi = folder / "multi"
    out = _run(([sys.executable, "-m", "carx_jax.report", str(multi)], str(folder)))
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stdout + out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "job 1 (agent.eta=-1.0): failed: agent.eta = -1.0: must be >= 0"
    assert lines[-1].startswith("3 jobs, 2 ok, 1 failed: wrote ")
    with open(multi / "sweep.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    # job 0: rows 0-3, job 1: row 4 (failed), job 2: rows 5-8
    assert [(r["job"], r["status"], r["agent.eta"]) for r in rows][::4] == [
        ("0", "ok", "1.0"), ("1", "failed", "-1.0"), ("2", "ok", "2.0")]
    assert len(rows) == 2 * 2 * 2 + 1  # 2 ok jobs x 2 conditions x 2 agents, 1 failed row
    good = [r for r in rows if r["status"] == "ok"]
    assert all(r["episodes"] == "8" and r["mean_surprise"] != "" for r in good)
    (failed,) = [r for r in rows if r["status"] == "failed"]
    assert failed["mean_surprise"] == "" and failed["condition"] == ""
    assert (multi / "plots" / "mean_surprise__agent.eta.png").is_file()  # plotted from the 2 good jobs


def test_report_error_json_wins_over_a_stale_summary(tmp_path):
    """A job folder whose last attempt failed is failed, even beside an earlier attempt's summary.json."""
    d = tmp_path / "m" / "0"
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text("- agent.eta=-1.0\n")
    (d / "summary.json").write_text(json.dumps({"conditions": {"coupled": {"agents": []}}}))
    (d / "error.json").write_text(json.dumps({"error": "agent.eta = -1.0: must be >= 0", "type": "ConfigError"}))
    result = report.write_report(tmp_path / "m")
    assert (result["ok"], result["failed"]) == (0, 1)
    assert result["failures"] == ["job 0 (agent.eta=-1.0): failed: agent.eta = -1.0: must be >= 0"]
    (d / "error.json").write_text("{not json")
    assert "error.json unreadable" in report.write_report(tmp_path / "m")["failures"][0]


@pytest.mark.slow
def test_vectorized_sweep_with_a_bad_value_is_refused_whole_before_compiling(runs):
    out, folder = runs["vec_bad"]
    assert out.returncode == 2, out.stderr
    line = one_error_line(out)
    assert line.startswith("carx-jax: error: mc.vectorize_sweep: sweep job 1 (agent.eta=-1.0): "
                           "agent.eta = -1.0: must be >= 0; nothing was run"), line
    assert_clean(out)
    assert not (folder / "bad").exists()


@pytest.mark.slow
def test_vectorized_sweep_from_a_searchpath_preset_runs(runs):
    """Positive control for the refusal above: the same preset mechanism with valid values runs."""
    out, folder = runs["vec_good"]
    assert out.returncode == 0, out.stderr
    for k, eta in enumerate((1.0, 2.0)):
        summary = json.loads((folder / "good" / str(k) / "summary.json").read_text())
        assert summary["config"]["agent"]["eta"] == eta
    assert report.main([str(folder / "good"), "--quiet"]) == 0


@pytest.mark.slow
def test_vectorized_sweep_of_shapes_is_refused_and_leaves_no_job_folders(runs):
    out, folder = runs["vec_shape"]
    assert out.returncode == 2, out.stderr
    line = one_error_line(out)
    assert line.startswith("carx-jax: error: mc.vectorize_sweep: job 1 differs from job 0 in agent.n_grid"), line
    assert_clean(out)
    assert not (folder / "grid").exists()


@pytest.mark.slow
def test_vectorized_sweep_under_multirun_is_refused(runs):
    out, folder = runs["vec_multirun"]
    assert out.returncode == 2, out.stderr
    line = one_error_line(out)
    assert line == "carx-jax: error: mc.vectorize_sweep = True: runs a sweep inside one job; start it without -m/--multirun"
    assert_clean(out)
    assert not (folder / "vm").exists()


@pytest.mark.slow
def test_mismatched_run_folder_refused_before_hydra_rewrites_it(runs):
    out, folder = runs["mismatch"]
    assert out.returncode == 2, out.stderr
    line = one_error_line(out)
    assert line.startswith(f"carx-jax: error: {folder / 'run'} holds a run with another config"), line
    assert "steps (folder: 5, now: 6)" in line
    assert_clean(out)
    run = folder / "run"
    assert (run / ".hydra" / "overrides.yaml").read_text() == "- steps=5\n"  # the folder's record is intact
    assert sorted(p.name for p in run.iterdir()) == [".hydra", "mc_config.json"]
    assert json.loads((run / "mc_config.json").read_text())["steps"] == 5


@pytest.mark.slow
@pytest.mark.parametrize("job, what", [
    ("stale", "by engine code 000000000000, and the engine's code is now "),
    ("device", "on gpu (NVIDIA H100 80GB HBM3), and this process runs on cpu "),
])
def test_chunks_of_other_engine_code_or_devices_refused_before_hydra_rewrites_the_folder(runs, job, what):
    out, folder = runs[job]
    assert out.returncode == 2, out.stderr
    line = one_error_line(out)
    run = folder / "run"
    assert line.startswith(f"carx-jax: error: {run / 'chunks' / 'chunk_000000.npz'} was computed {what}"), line
    assert f"Delete {run / 'chunks'} to run the folder afresh" in line
    assert_clean(out)
    assert (run / ".hydra" / "overrides.yaml").read_text() == "- steps=5\n"
    assert sorted(p.name for p in run.iterdir()) == [".hydra", "chunks", "mc_config.json"]
    assert [p.name for p in (run / "chunks").iterdir()] == ["chunk_000000.npz"]


def test_bad_values_refused_by_dataclasses_too():
    """The same checks hold for the Python API without Hydra (dataclasses.replace)."""
    import dataclasses

    import carx_jax

    base = carx_jax.ExperimentConfig()
    with pytest.raises(ConfigError, match=r"^seed = 4294967296: must be an integer >= 0 and <= 4294967295$"):
        dataclasses.replace(base, seed=2**32)
    with pytest.raises(ConfigError, match=r"^episodes = 4294967297: "):
        dataclasses.replace(base, episodes=2**32 + 1)
    assert dataclasses.replace(base, seed=2**32 - 1).seed == 2**32 - 1
    assert to_dict(dataclasses.replace(base, episodes=2**32))["episodes"] == 2**32
