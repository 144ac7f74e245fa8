"""python -m carx_jax.report.chain on synthetic job folders: the numbers are recomputed here from the arrays."""

import csv
import json
import math

import numpy as np
import pytest

from carx_jax.report import chain

METRICS = ("mean_surprise", "mean_goal_nll", "final_error", "settle_step")


def _job(path, rng, n, episodes=400, conds=("coupled", "neighbours", "uncoupled")):
    path.mkdir(parents=True)
    arrays = {}
    for k, c in enumerate(conds):
        arrays[f"{c}/mean_surprise"] = rng.normal(1.0 + 0.1 * k, 0.2, (episodes, n))
        arrays[f"{c}/mean_goal_nll"] = rng.normal(1.5, 0.1, (episodes, n))
        arrays[f"{c}/final_error"] = np.abs(rng.normal(0.1 * (k + 1), 0.05, (episodes, n)))
        settle = rng.integers(1, 90, (episodes, n)).astype(np.int32)
        settle[rng.random((episodes, n)) < 0.1] = -1  # some masses never settle
        arrays[f"{c}/settle_step"] = settle
    np.savez(path / "episodes.npz", **arrays)
    (path / "summary.json").write_text(json.dumps({"condition_order": list(conds), "reference": conds[0]}))
    (path / "mc_config.json").write_text(json.dumps({"agent": {"memory_y": 2, "memory_u": 2, "memory_other_y": 2}}))
    (path / "run_info.json").write_text(json.dumps({
        "seconds": {"chunks": 5.0, "first_call_with_compile": 3.0, "total": 5.5},
        "execution": {"mc": {"chunk_size": 100}}}))
    return arrays


def test_rows_recomputed_from_the_arrays(tmp_path):
    rng = np.random.default_rng(0)
    jobs = {n: _job(tmp_path / str(j), rng, n) for j, n in enumerate((2, 4))}
    assert chain.main([str(tmp_path)]) == 0
    rows = list(csv.DictReader(open(tmp_path / "chain.csv")))
    assert len(rows) == 6
    for row in rows:
        n = int(row["n_agents"])
        a, c = jobs[n], row["condition"]
        assert int(row["regressor_dim"]) == 2 + (n - 1) * 2 + 2
        e = np.asarray(a[f"{c}/mean_surprise"]).mean(axis=1)
        se = e.std(ddof=1) / math.sqrt(e.size)
        assert float(row["mean_surprise"]) == pytest.approx(e.mean(), rel=1e-12)
        assert float(row["mean_surprise_hi"]) - float(row["mean_surprise"]) == pytest.approx(1.959964 * se, rel=1e-5)
        s = np.asarray(a[f"{c}/settle_step"])
        ok = np.all(s >= 1, axis=1)
        assert float(row["settled_share"]) == pytest.approx(ok.mean())
        assert float(row["settle_step"]) == pytest.approx(s[ok].max(axis=1).mean())
        if c != "coupled":
            d = np.asarray(a[f"{c}/final_error"]).mean(axis=1) - np.asarray(a["coupled/final_error"]).mean(axis=1)
            assert float(row["paired_final_error_diff"]) == pytest.approx(d.mean(), rel=1e-12)
            assert float(row["paired_final_error_share_better"]) == pytest.approx(np.mean(d < 0))
        else:
            assert row["paired_final_error_diff"] == ""
        # throughput: the episodes after the first chunk, all conditions, over the seconds after the first call
        assert float(row["episodes_per_s_warm"]) == pytest.approx((400 - 100) * 3 / 2.0)
    md = (tmp_path / "chain.md").read_text()
    assert md.count("\n") == 2 + 6 and "| 4 | 10 | uncoupled |" in md
    assert (tmp_path / "chain.png").stat().st_size > 10_000


def test_a_folder_without_jobs_says_so(tmp_path, capsys):
    assert chain.main([str(tmp_path)]) == 2
    assert "no job folders" in capsys.readouterr().err
    assert chain.main([str(tmp_path / "nope")]) == 2
