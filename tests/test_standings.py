"""Standings: the task score, its paired comparison with the reference, the table and the figure."""

from __future__ import annotations

import json

import numpy as np
import pytest

from carx_jax import standings
from carx_jax.summary import Task

Z95 = 1.959963984540054


def _metrics(rng, n, agents=2, shift=0.0, finite=None):
    return {"mean_goal_nll": rng.normal(1.0 + shift, 0.3, (n, agents)),
            "final_error": np.abs(rng.normal(0.1, 0.05, (n, agents))),
            "control_effort": rng.uniform(0.0, 1.0, (n, agents)),
            "finite": np.ones(n, bool) if finite is None else finite}


def _mean_ci(x):
    m, se = x.mean(), x.std(ddof=1) / np.sqrt(x.size)
    return m, m - Z95 * se, m + Z95 * se


def test_scores_pairs_and_shares_match_a_direct_computation():
    rng = np.random.default_rng(3)
    n = 400
    fin = np.ones(n, bool)
    fin[[5, 17]] = False
    res = {"ref": _metrics(rng, n), "b": _metrics(rng, n, shift=-0.05, finite=fin)}
    res["b"]["mean_goal_nll"][:10] = res["ref"]["mean_goal_nll"][:10]  # ten exact ties (5 of them not finite)
    rows = {r.condition: r for r in standings.standings(res, "ref", controllers={"ref": "x", "b": "y"})}
    score_ref = res["ref"]["mean_goal_nll"].sum(axis=1)
    score_b = res["b"]["mean_goal_nll"].sum(axis=1)
    m, lo, hi = _mean_ci(score_b[fin])
    assert rows["b"].score["mean"] == pytest.approx(m, rel=1e-12)
    assert rows["b"].score["ci95"] == pytest.approx([lo, hi], rel=1e-12)
    assert rows["b"].diverged == 2 and rows["b"].episodes == n and rows["ref"].diverged == 0
    d = score_b[fin] - score_ref[fin]
    assert rows["b"].vs_reference["mean"] == pytest.approx(d.mean(), rel=1e-12)
    assert rows["b"].beats["n"] == n - 2
    assert rows["b"].beats["share"] == pytest.approx(np.mean(d < 0), rel=1e-12)
    assert rows["b"].ties == 9  # rows 0-9 tie, row 5 is not finite
    lo, hi = rows["b"].beats["ci95"]
    assert lo < rows["b"].beats["share"] < hi
    fe = res["b"]["final_error"][fin].mean(axis=1)
    assert rows["b"].final_error["mean"] == pytest.approx(fe.mean(), rel=1e-12)
    assert rows["ref"].vs_reference is None and rows["ref"].beats is None and rows["ref"].ties is None
    assert rows["b"].controller == "y"


def test_a_passive_agent_adds_no_control_effort():
    rng = np.random.default_rng(4)
    res = {"a": _metrics(rng, 50, agents=2)}
    task = Task(outputs=("o1", "o2"), inputs=("f",), drives=(0, None), u_min=(-1.0,), u_max=(1.0,),
                step_seconds=0.1, goal_mean=(1.0, 1.0), goal_var=(1.0, 1.0))
    (row,) = standings.standings(res, "a", task)
    assert row.control_effort["mean"] == pytest.approx(res["a"]["control_effort"][:, 0].mean(), rel=1e-12)
    both = standings.standings(res, "a")[0]
    assert both.control_effort["mean"] == pytest.approx(res["a"]["control_effort"].sum(axis=1).mean(), rel=1e-12)


def test_bad_input_is_refused():
    rng = np.random.default_rng(5)
    with pytest.raises(ValueError, match="reference 'c' is not one of the conditions a, b"):
        standings.standings({"a": _metrics(rng, 5), "b": _metrics(rng, 5)}, "c")
    with pytest.raises(ValueError, match="same episodes"):
        standings.standings({"a": _metrics(rng, 5), "b": _metrics(rng, 6)}, "a")


def test_the_table_is_sorted_best_first_and_names_the_reference(tmp_path):
    rng = np.random.default_rng(6)
    res = {"ref": _metrics(rng, 100), "worse": _metrics(rng, 100, shift=2.0), "better": _metrics(rng, 100, shift=-2.0)}
    rows = standings.standings(res, "ref")
    md = standings.markdown(rows, "ref")
    body = [line for line in md.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert [line.split(" | ")[1] for line in body] == ["better", "**ref**", "worse"]
    assert "share beating ref" in md
    data = standings.to_json(rows, "ref")
    json.dumps(data, allow_nan=False)
    assert [c["condition"] for c in data["conditions"]] == ["ref", "worse", "better"]

    from carx_jax.plots import standings_figure

    path = standings_figure(rows, "ref", tmp_path, fmt="png")
    assert path.name == "standings.png" and path.stat().st_size > 5_000
    with pytest.raises(ValueError, match="unknown fmt .bmp."):
        standings_figure(rows, "ref", tmp_path, fmt="bmp")


def test_a_run_writes_its_standings_and_they_reload_from_the_folder(tmp_path):
    from carx_jax import load_config
    from carx_jax.experiment import run

    cfg = load_config(["episodes=40", "steps=20", "conditions=[coupled,zero,uncoupled]", "output.figures=false"])
    run(cfg, tmp_path)
    data = json.loads((tmp_path / "standings.json").read_text())
    assert data["reference"] == "coupled" and [c["condition"] for c in data["conditions"]] == [
        "coupled", "zero", "uncoupled"]
    with np.load(tmp_path / "episodes.npz") as z:
        zero = z["zero/mean_goal_nll"].sum(axis=1)
        coupled = z["coupled/mean_goal_nll"].sum(axis=1)
    assert data["conditions"][1]["beats"]["share"] == pytest.approx(np.mean(zero < coupled), abs=1e-15)
    rows, ref = standings.from_run_folder(tmp_path)
    assert ref == "coupled" and standings.to_json(rows, ref) == data
    assert "| zero | zero |" in (tmp_path / "standings.md").read_text()


def test_the_command_rewrites_a_folders_standings_and_refuses_a_bad_folder(tmp_path, capsys):
    from carx_jax import load_config
    from carx_jax.experiment import run

    cfg = load_config(["episodes=16", "steps=10", "conditions=[coupled,zero]", "output.figures=false"])
    run(cfg, tmp_path)
    before = (tmp_path / "standings.json").read_bytes()
    (tmp_path / "standings.md").unlink()
    assert standings.main([str(tmp_path)]) == 0
    assert (tmp_path / "standings.json").read_bytes() == before
    assert (tmp_path / "standings.md").is_file() and (tmp_path / "standings.png").is_file()
    assert standings.main([str(tmp_path / "missing")]) == 2
    assert "error" in capsys.readouterr().err
