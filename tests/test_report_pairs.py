"""python -m carx_jax.report.pairs: paired differences of any two conditions of a run."""

import numpy as np
import pytest

from carx_jax.report import pairs


def _run(tmp_path, rng):
    n = 400
    a = rng.normal(1.0, 0.1, (n, 2))
    b = a + rng.normal(-0.01, 0.02, (n, 2))
    b[3, 0] = np.nan  # one episode not finite in b: left out of agent 1's pair
    effort_a = np.c_[np.full(n, np.nan), rng.uniform(0, 1, n)]
    effort_b = np.c_[np.full(n, np.nan), rng.uniform(0, 1, n)]
    np.savez(tmp_path / "episodes.npz", **{"A/mean_goal_nll": a, "B/mean_goal_nll": b,
                                           "A/control_effort": effort_a, "B/control_effort": effort_b,
                                           "zero/mean_goal_nll": a})
    return a, b, effort_a, effort_b


def test_the_table_holds_each_pairs_paired_statistics(tmp_path, rng):
    a, b, ea, eb = _run(tmp_path, rng)
    assert pairs.main([str(tmp_path), "--pair", "B:A"]) == 0
    text = (tmp_path / "pairs.md").read_text()
    assert "--pair B:A" in text  # the command that regenerates it
    table = pairs.rows(dict(np.load(tmp_path / "episodes.npz")), [("B", "A")])
    nll = [r for r in table if r["metric"] == "goal NLL"]
    assert [r["agent"] for r in nll] == [1, 2]
    ok = np.isfinite(b[:, 0])
    d = b[ok, 0] - a[ok, 0]
    se = d.std(ddof=1) / np.sqrt(d.size)
    assert nll[0]["n"] == ok.sum() == 399
    assert nll[0]["diff"] == pytest.approx(d.mean(), rel=1e-12)
    assert nll[0]["ci"][0] < d.mean() - 1.9 * se and nll[0]["ci"][1] > d.mean() + 1.9 * se
    assert nll[0]["share_better"] == pytest.approx(np.mean(d < 0), abs=1e-12)
    assert nll[0]["first"] == pytest.approx(a[ok, 0].mean()) and nll[0]["second"] == pytest.approx(b[ok, 0].mean())
    effort = [r for r in table if r["metric"] == "control effort"]
    assert [r["agent"] for r in effort] == [2]  # agent 1 records no control effort (all NaN): no row
    assert effort[0]["share_better"] == pytest.approx(np.mean(eb[:, 1] < ea[:, 1]), abs=1e-12)


def test_an_unknown_condition_or_a_bad_pair_is_one_clear_error(tmp_path, rng, capsys):
    _run(tmp_path, rng)
    with pytest.raises(SystemExit):
        pairs.main([str(tmp_path), "--pair", "C:A"])
    assert "no condition 'C' in the run (it has A, B, zero)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        pairs.main([str(tmp_path), "--pair", "BA"])
    assert "expected SECOND:FIRST" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        pairs.main([str(tmp_path / "nowhere"), "--pair", "B:A"])
    assert "episodes.npz: no such file" in capsys.readouterr().err
    assert not (tmp_path / "pairs.md").exists()
