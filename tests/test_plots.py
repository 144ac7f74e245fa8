"""Paper-layout figures: written atomically, one per quantity, inputs validated."""

import numpy as np
import pytest

from carx_jax import Trajectory
from carx_jax.plots import paper_figures


def fake(rng, episodes=2, steps=15, agents=2):
    a = lambda: rng.standard_normal((episodes, steps, agents))  # noqa: E731
    return Trajectory(y=a(), u=np.clip(a(), -1, 1), z=a(), pred_mean=a(), pred_var=np.abs(a()),
                      surprise=a(), goal_nll=np.abs(a()))


def test_writes_four_figures(tmp_path, rng):
    trajs = {"coupled": fake(rng), "uncoupled": fake(rng)}
    paths = paper_figures(trajs, step_seconds=1.2, goal_mean=(1, 2), goal_var=(1, 1), u_limits=(-1, 1),
                          outdir=tmp_path / "figs", episode=1)
    assert [p.name for p in paths] == ["observations.png", "controls.png", "goal_alignment.png", "surprise.png"]
    assert all(p.stat().st_size > 5000 for p in paths)
    assert sorted(q.name for q in (tmp_path / "figs").iterdir()) == sorted(p.name for p in paths)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(episode=5), "valid range is 0..1"),
        (dict(goal_mean=(1,)), "goal_mean"),
        (dict(fmt="jpg"), "jpg"),
    ],
)
def test_bad_inputs_fail_before_writing(tmp_path, rng, kwargs, match):
    args = dict(step_seconds=1.2, goal_mean=(1, 2), goal_var=(1, 1), u_limits=(-1, 1), outdir=tmp_path / "f")
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        paper_figures({"coupled": fake(rng)}, **args)
    assert not (tmp_path / "f").exists()
