"""The carx-jax command: files it writes, and bad input handled without a traceback or compile."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

FIELDS = ("y", "u", "z", "pred_mean", "pred_var", "surprise", "goal_nll", "efe")


def run_cli(tmp_path, *overrides, log_compiles=False):
    env = {**os.environ, "JAX_LOG_COMPILES": "1" if log_compiles else "0", "HYDRA_FULL_ERROR": "0"}
    return subprocess.run(
        [sys.executable, "-m", "carx_jax.cli", f"hydra.run.dir={tmp_path / 'run'}", "mc.compile_cache=off",
         *overrides],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
    )


@pytest.mark.slow
def test_cli_writes_summary_trajectories_and_figures(tmp_path):
    out = run_cli(tmp_path, "episodes=8", "steps=12", "mc.keep_trajectories=5", "mc.chunk_size=3",
                  log_compiles=True)
    assert out.returncode == 0, out.stderr
    assert "Compiling" in out.stdout + out.stderr  # positive control for the no-compile test below
    run = tmp_path / "run"
    summary = json.loads((run / "summary.json").read_text())
    assert set(summary["conditions"]) == {"coupled", "uncoupled"}
    for cond in summary["conditions"].values():
        assert cond["episodes"] == 8 and cond["diverged"] == 0
        assert [a["agent"] for a in cond["agents"]] == [0, 1]
        s = cond["agents"][0]["mean_surprise"]
        assert s["ci95"][0] <= s["mean"] <= s["ci95"][1] and s["n"] == 8
    assert summary["config"]["episodes"] == 8
    (paired,) = summary["paired"]
    assert (paired["first"], paired["second"]) == ("coupled", "uncoupled") and len(paired["agents"]) == 2
    assert summary["reference"] == "coupled" and summary["condition_order"] == ["coupled", "uncoupled"]
    assert "## Paired" in (run / "summary.md").read_text()
    data = np.load(run / "trajectories.npz")
    for cond in ("coupled", "uncoupled"):
        for f in FIELDS:
            assert data[f"{cond}/{f}"].shape == (5, 12, 2)  # mc.keep_trajectories=5
    np.testing.assert_allclose(data["time"], 1.2 * np.arange(1, 13))
    episodes = np.load(run / "episodes.npz")
    assert episodes["coupled/mean_surprise"].shape == (8, 2) and episodes["uncoupled/finite"].shape == (8,)
    assert episodes["coupled/control_effort"].shape == (8, 2)
    for name in ("observations", "controls", "goal_alignment", "surprise", "mc_surprise", "mc_goal_alignment",
                 "mc_position", "mc_control", "mc_paired_differences"):
        assert (run / f"{name}.png").stat().st_size > 10_000, name
    info = json.loads((run / "run_info.json").read_text())
    assert info["environment"]["x64"] is True
    assert not list(run.glob(".*.tmp"))  # no temporary files left behind


@pytest.mark.slow
@pytest.mark.parametrize(
    "override,field",
    [
        ("plant.obs_noise_var=-1", "plant.obs_noise_var"),
        ("agent.n_grid=1", "agent.n_grid"),
        ("plant.integrator=rk4", "plant.integrator"),
        ("steps=0", "steps"),
    ],
)
def test_cli_bad_value_one_clear_line_no_traceback_no_compile(tmp_path, override, field):
    out = run_cli(tmp_path, override, log_compiles=True)
    assert out.returncode == 2
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"carx-jax: error: {field} = "), out.stderr
    assert "Traceback" not in out.stderr + out.stdout
    assert "Compiling" not in out.stderr + out.stdout
    assert not (tmp_path / "run").exists()  # validated before Hydra makes the folder


@pytest.mark.slow
def test_cli_unknown_key_fails(tmp_path):
    out = run_cli(tmp_path, "agent.colour=red")
    assert out.returncode != 0
    assert "agent.colour" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.slow
def test_cli_vectorized_sweep_matches_multirun(tmp_path):
    common = ["+sweep=noise", "episodes=6", "steps=10", "mc.keep_trajectories=2", "output.figures=false"]
    env = {**os.environ, "JAX_LOG_COMPILES": "0"}
    multi = subprocess.run([sys.executable, "-m", "carx_jax.cli", "-m", *common, f"hydra.sweep.dir={tmp_path / 'm'}"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert multi.returncode == 0, multi.stderr
    vec = subprocess.run([sys.executable, "-m", "carx_jax.cli", *common, "mc.vectorize_sweep=true",
                          f"hydra.run.dir={tmp_path / 'v'}"], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=600)
    assert vec.returncode == 0, vec.stderr
    for k, var in enumerate([1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2]):
        a = json.loads((tmp_path / "m" / str(k) / "summary.json").read_text())
        b = json.loads((tmp_path / "v" / str(k) / "summary.json").read_text())
        assert a["config"]["plant"]["obs_noise_var"] == b["config"]["plant"]["obs_noise_var"] == var
        # execution settings (mc.vectorize_sweep among them) are in run_info.json, not summary.json
        assert (tmp_path / "m" / str(k) / "summary.json").read_bytes() == (tmp_path / "v" / str(k) / "summary.json").read_bytes()
    bad = subprocess.run([sys.executable, "-m", "carx_jax.cli", "+sweep=grid", "mc.vectorize_sweep=true",
                          "episodes=4", f"hydra.run.dir={tmp_path / 'g'}"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "agent.n_grid" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.slow
def test_launchers_give_the_basic_launcher_numbers(tmp_path):
    """joblib (hydra/launcher=local) and submitit's local executor run the same jobs to the same bits."""
    common = ["+sweep=eta", "episodes=4", "steps=8", "mc.keep_trajectories=1", "output.figures=false",
              "mc.compile_cache=off"]
    env = {**os.environ, "JAX_LOG_COMPILES": "0"}
    launchers = (("basic", []), ("joblib", ["hydra/launcher=local"]), ("submitit", ["hydra/launcher=submitit_local"]))
    for name, extra in launchers:
        out = subprocess.run([sys.executable, "-m", "carx_jax.cli", "-m", *common, *extra,
                              f"hydra.sweep.dir={tmp_path / name}"], cwd=tmp_path, env=env, capture_output=True,
                             text=True, timeout=600)
        assert out.returncode == 0, out.stderr
    assert "joblib" in (tmp_path / "joblib" / "multirun.yaml").read_text().lower()
    for k in range(6):
        a = json.loads((tmp_path / "basic" / str(k) / "summary.json").read_text())
        for name in ("joblib", "submitit"):
            assert json.loads((tmp_path / name / str(k) / "summary.json").read_text()) == a, (name, k)


@pytest.mark.slow
def test_slurm_launcher_config_composes(tmp_path):
    """No SLURM here: check that hydra/launcher=slurm composes into submitit's SLURM launcher with our values."""
    out = subprocess.run([sys.executable, "-m", "carx_jax.cli", "hydra/launcher=slurm", "--cfg", "hydra"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "submitit_launcher.SlurmLauncher" in out.stdout
    assert "timeout_min: 120" in out.stdout and "gpus_per_node: 1" in out.stdout


@pytest.mark.slow
def test_bad_sweep_job_fails_alone_with_the_joblib_launcher(tmp_path):
    """Jobs in other processes (hydra/launcher=local): the failure is still recorded, named, and exits 1."""
    out = subprocess.run([sys.executable, "-m", "carx_jax.cli", "-m", "hydra/launcher=local", "agent.eta=1.0,-1.0",
                          "episodes=4", "steps=4", "agent.n_grid=11", "mc.keep_trajectories=1", "output.figures=false",
                          "mc.compile_cache=off", "mc.progress=off", f"hydra.sweep.dir={tmp_path / 'j'}"],
                         cwd=tmp_path, env={**os.environ, "JAX_LOG_COMPILES": "0"}, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 1, out.stderr
    assert "Traceback" not in out.stderr
    assert json.loads((tmp_path / "j" / "0" / "summary.json").read_text())["config"]["agent"]["eta"] == 1.0
    assert json.loads((tmp_path / "j" / "1" / "error.json").read_text())["error"] == "agent.eta = -1.0: must be >= 0"
    assert not (tmp_path / "j" / "1" / "summary.json").exists()
    assert out.stderr.rstrip().splitlines()[-1].startswith("  job 1 (agent.eta=-1.0 ")


@pytest.mark.slow
def test_cli_runs_four_conditions_and_writes_every_file_for_them(tmp_path):
    out = run_cli(tmp_path, "conditions=[coupled,uncoupled,zero,constant]", "episodes=6", "steps=10",
                  "mc.keep_trajectories=3")
    assert out.returncode == 0, out.stderr
    run = tmp_path / "run"
    summary = json.loads((run / "summary.json").read_text())
    names = ["coupled", "uncoupled", "zero", "constant"]
    assert summary["condition_order"] == names
    assert [p["second"] for p in summary["paired"]] == names[1:]
    md = (run / "summary.md").read_text()
    assert all(f"## Condition: {n}" in md for n in names) and md.count("## Paired:") == 3
    episodes, traj = np.load(run / "episodes.npz"), np.load(run / "trajectories.npz")
    for n in names:
        assert episodes[f"{n}/control_effort"].shape == (6, 2) and traj[f"{n}/u"].shape == (3, 10, 2)
    assert "zero/mean_surprise" not in episodes.files and "zero/surprise" not in traj.files
    for n in names[1:]:
        assert (run / f"mc_paired_{n}.png").stat().st_size > 10_000
    assert not (run / "mc_paired_differences.png").exists()


def test_cli_names_a_plugin_it_cannot_import(tmp_path):
    env = {**os.environ, "CARX_JAX_PLUGINS": "no_such_module_here"}
    out = subprocess.run([sys.executable, "-m", "carx_jax.cli", f"hydra.run.dir={tmp_path / 'run'}"], cwd=tmp_path,
                         env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "carx-jax: error: CARX_JAX_PLUGINS: cannot import 'no_such_module_here' (No module named 'no_such_module_here')"]
