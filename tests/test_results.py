"""carx_jax.results: load_run (one run folder) and load_sweep (a multirun folder as a DataFrame)."""

import dataclasses
import json
import sys

import numpy as np
import pytest
from sweep_builder import CONDITIONS, HALF, METRICS, make_summary, set_path, value, write_job

from carx_jax.report import aggregate
from carx_jax.results import Run, RunError, load_run, load_sweep
from carx_jax.summary import Summary, SummaryError

NAMES = list(CONDITIONS)
EPISODES, STEPS, KEPT = 7, 5, 3


def episode_arrays(rng):
    """episodes.npz's content: (episodes, agents) per metric, finite (episodes,), per condition."""
    out = {}
    for name in NAMES:
        for m in METRICS:
            out[f"{name}/{m}"] = rng.normal(size=(EPISODES, 2))
        out[f"{name}/settle_step"] = rng.integers(-1, STEPS, size=(EPISODES, 2))
        out[f"{name}/finite"] = rng.random(EPISODES) > 0.2
    return out


def trajectory_arrays(rng):
    out = {f"{name}/{f}": rng.normal(size=(KEPT, STEPS, 2)) for name in NAMES for f in ("y", "u", "z", "goal_nll")}
    out["time"] = 0.05 * np.arange(1, STEPS + 1)
    return out


@pytest.fixture
def run_dir(tmp_path, rng):
    d = tmp_path / "run"
    d.mkdir()
    summary = make_summary(3)
    summary.save(d / "summary.json")
    ep, tr = episode_arrays(rng), trajectory_arrays(rng)
    np.savez(d / "episodes.npz", **ep)
    np.savez(d / "trajectories.npz", **tr)
    return d, summary, ep, tr


def test_load_run_reads_every_file(run_dir):
    d, summary, ep, tr = run_dir
    run = load_run(d)
    assert isinstance(run, Run) and run.path == d
    assert run.summary == summary
    assert run.config == summary.config == {"episodes": 20, "job": 3}
    # Condition names with underscores come back whole, in the summary's order.
    assert list(run.episodes) == NAMES and list(run.trajectories) == NAMES
    for name in NAMES:
        assert sorted(run.episodes[name]) == sorted([*METRICS, "finite"])
        for m, a in run.episodes[name].items():
            np.testing.assert_array_equal(a, ep[f"{name}/{m}"])
            assert a.dtype == ep[f"{name}/{m}"].dtype
        assert sorted(run.trajectories[name]) == ["goal_nll", "u", "y", "z"]
        np.testing.assert_array_equal(run.trajectories[name]["y"], tr[f"{name}/y"])
    np.testing.assert_array_equal(run.time, tr["time"])
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.summary = None


def test_load_run_without_npz_files(run_dir):
    d = run_dir[0]
    (d / "episodes.npz").unlink()
    (d / "trajectories.npz").unlink()
    run = load_run(str(d))
    assert (run.episodes, run.trajectories, run.time) == ({}, {}, None)
    assert run.summary.names == tuple(NAMES)


def test_load_run_format_1_keys(tmp_path, rng):
    """Format-1 files named arrays "<condition>_<name>": split at the summary's condition names."""
    d = tmp_path / "old"
    d.mkdir()
    conditions = {"coupled": "arx_efe", "coupled_x": "arx_efe"}  # one name is a prefix of the other
    make_summary(0, conditions).save(d / "summary.json")
    arrays = {"coupled_mean_goal_nll": rng.normal(size=(4, 2)), "coupled_x_mean_goal_nll": rng.normal(size=(4, 2))}
    np.savez(d / "episodes.npz", **arrays)
    run = load_run(d)
    np.testing.assert_array_equal(run.episodes["coupled"]["mean_goal_nll"], arrays["coupled_mean_goal_nll"])
    np.testing.assert_array_equal(run.episodes["coupled_x"]["mean_goal_nll"], arrays["coupled_x_mean_goal_nll"])


def test_load_run_errors(tmp_path, run_dir):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_run(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match=f"{empty} has no summary.json"):
        load_run(empty)
    (empty / "error.json").write_text(json.dumps({"error": "x"}))
    with pytest.raises(FileNotFoundError, match="holds error.json"):
        load_run(empty)
    d = run_dir[0]
    np.savez(d / "episodes.npz", **{"other/mean_goal_nll": np.zeros((2, 2))})
    with pytest.raises(RunError, match="condition 'other', which summary.json does not have"):
        load_run(d)
    np.savez(d / "episodes.npz", loose=np.zeros((2, 2)))
    with pytest.raises(RunError, match="'loose' is not named '<condition>/<name>'"):
        load_run(d)
    (d / "trajectories.npz").write_bytes(b"not a zip")
    (d / "episodes.npz").unlink()
    with pytest.raises(RunError, match="trajectories.npz: cannot read") as info:
        load_run(d)
    assert isinstance(info.value, SummaryError)  # one except clause takes every layout problem
    data = json.loads((d / "summary.json").read_text())
    del data["conditions"]
    (d / "summary.json").write_text(json.dumps(data))
    with pytest.raises(SummaryError, match="summary.conditions must be a mapping"):
        load_run(d)


# --------------------------------------------------------------------------- load_sweep


KINDS = [  # (eta: float, steps: int, integrator: str, goal_mean: list) per job
    (1e-05, 30, "verlet", [1.0, 2.5]),
    (0.5, 60, "euler", [3.0, 4.0]),
]


@pytest.fixture
def sweep_dir(tmp_path):
    root = tmp_path / "multi"
    for k, (eta, steps, integ, goal) in enumerate(KINDS):
        config = {}
        for key, v in (("agent.eta", eta), ("steps", steps), ("plant.integrator", integ), ("agent.goal_mean", goal)):
            set_path(config, key, v)
        overrides = [f"agent.eta={eta!r}", f"steps={steps}", f"plant.integrator={integ}",
                     f"agent.goal_mean=[{goal[0]},{goal[1]}]"] + (["seed=4"] if k == 0 else [])
        write_job(root, str(k), overrides, make_summary(k), config)
    # A failed job: no summary, no config.yaml; its overrides typed from their text.
    write_job(root, "2", ["agent.eta=-1.0", "steps=90", "plant.integrator=verlet", "agent.goal_mean=[0,0]"])
    return root


def test_load_sweep_typed_columns(sweep_dir):
    import pandas as pd

    frame = load_sweep(sweep_dir)
    rows = aggregate(sweep_dir)
    assert list(frame.columns) == list(rows[0])
    assert len(frame) == len(rows) == 2 * 4 * 2 + 1
    dtypes = frame.dtypes.astype(str).to_dict()
    assert dtypes["agent.eta"] == "float64"
    assert dtypes["steps"] == "int64"
    assert dtypes["seed"] == "Int64"  # only job 0 sets it: nullable
    assert dtypes["plant.integrator"] == dtypes["agent.goal_mean"] == "object"
    assert dtypes["agent"] == dtypes["episodes"] == dtypes["diverged"] == "Int64"
    assert dtypes["job"] == dtypes["condition"] == dtypes["controller"] == "object"
    stats = [c for c in frame.columns if c.startswith(("mean_", "final_", "paired_", "settle"))]
    assert stats and all(dtypes[c] == "float64" for c in stats)
    first = frame.iloc[0]
    assert first["agent.eta"] == 1e-05 and first["steps"] == 30 and first["plant.integrator"] == "verlet"
    assert first["agent.goal_mean"] == (1.0, 2.5)  # a list as a tuple (hashable: groupby works)
    assert first["mean_goal_nll_lo"] == value(0, 0, 0, "mean_goal_nll") - HALF
    assert frame.groupby("agent.goal_mean").size().to_dict() == {(0, 0): 1, (1.0, 2.5): 8, (3.0, 4.0): 8}
    # A metric a condition lacks, and every statistic of the failed job: NaN.
    zero = frame[frame.condition == "zero_u"]
    assert zero["mean_surprise"].isna().all() and zero["mean_goal_nll"].notna().all()
    failed = frame[frame.status == "failed"]
    assert len(failed) == 1 and failed["mean_goal_nll"].isna().all() and failed["agent"].isna().all()
    assert failed.iloc[0]["agent.eta"] == -1.0 and failed.iloc[0]["seed"] is pd.NA
    # The frame holds the same values as the rows of sweep.csv.
    for col in ("mean_goal_nll", "paired_final_error_diff", "settled_share"):
        expected = [np.nan if r[col] is None else r[col] for r in rows]
        np.testing.assert_array_equal(frame[col].to_numpy(), np.array(expected, dtype=float))


def test_load_sweep_without_pandas(sweep_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'carx-jax\[analysis\]'"):
        load_sweep(sweep_dir)


def test_load_sweep_missing_dir(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_sweep(tmp_path / "nope")


def test_summary_round_trip_of_the_builder(tmp_path):
    """The builder's summaries survive summary.json (so the tests above test what they mean to)."""
    s = make_summary(2)
    s.save(tmp_path / "summary.json")
    assert Summary.load(tmp_path / "summary.json") == s
