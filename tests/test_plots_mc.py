"""Monte Carlo figures: per-step bands from summary.json and per-episode paired differences."""

import copy
import json

import matplotlib
import numpy as np
import pytest

from carx_jax.plots import mc_band_figures, paired_difference_figure

T, A = 30, 2
FIELDS = ("surprise", "goal_nll", "position", "control")
BAND_ARGS = dict(step_seconds=0.5, goal_mean=(1.0, -0.5), goal_var=(0.04, 0.09), u_limits=(-1.0, 1.0))


def _curve(rng, level, decay, spread):
    """A (T, A) mean curve with a symmetric band that narrows over time, as nested lists."""
    t = np.arange(1, T + 1)[:, None]
    mean = level[None, :] + (3.0 - level[None, :]) * np.exp(-t / decay) + 0.05 * rng.standard_normal((T, A))
    half = spread / np.sqrt(t) * np.ones((1, A))
    return {"mean": mean.tolist(), "ci95_lo": (mean - half).tolist(), "ci95_hi": (mean + half).tolist()}


def fake_summary(rng):
    conds = {}
    for name, decay, episodes, diverged in (("coupled", 4.0, 10000, 0), ("uncoupled", 8.0, 10000, 3)):
        per_step = {
            "surprise": _curve(rng, np.array([0.5, 0.8]), decay, 0.3),
            "goal_nll": _curve(rng, np.array([0.2, 0.1]), decay, 0.2),
            "position": _curve(rng, np.array([1.0, -0.5]), decay, 0.2),
            "control": _curve(rng, np.array([0.1, -0.2]), decay, 0.1),
        }
        conds[name] = {"episodes": episodes, "diverged": diverged, "per_step": per_step}
    # Undefined values in every shape the JSON can take.
    ps = conds["coupled"]["per_step"]
    ps["surprise"]["mean"][0][0] = None  # one entry
    ps["surprise"]["ci95_lo"][0] = None  # a whole row
    for k in range(10, 30):  # a gap with one lone defined point (k = 13) in the middle
        if k != 13:
            ps["goal_nll"]["mean"][k][1] = None
    ps["position"]["ci95_hi"] = None  # a whole curve: no band at all
    conds["uncoupled"]["per_step"]["control"]["ci95_lo"] = [None] * T  # every row undefined
    return {"conditions": conds}


def fake_episodes(rng, episodes=200):
    first = {m: np.abs(rng.standard_normal((episodes, A))) for m in ("mean_surprise", "mean_goal_nll", "final_error")}
    second = {m: v + 0.3 + 0.5 * rng.standard_normal(v.shape) for m, v in first.items()}
    first["finite"] = np.ones(episodes, bool)
    second["finite"] = np.ones(episodes, bool)
    second["finite"][5] = False  # a diverged episode: its values must not count
    second["mean_surprise"][5] = np.inf
    return first, second


def test_band_figures_written(tmp_path, rng):
    summary = json.loads(json.dumps(fake_summary(rng)))  # exactly what summary.json gives back
    paths = mc_band_figures(summary, **BAND_ARGS, outdir=tmp_path / "figs")
    names = ["mc_surprise.png", "mc_goal_alignment.png", "mc_position.png", "mc_control.png"]
    assert [p.name for p in paths] == names
    assert all(p.stat().st_size > 10_000 for p in paths)
    assert sorted(q.name for q in (tmp_path / "figs").iterdir()) == sorted(names)  # no temporaries left


def test_band_figures_text(tmp_path, rng):
    with matplotlib.rc_context({"svg.fonttype": "none"}):  # keep text as text
        paths = mc_band_figures(fake_summary(rng), **BAND_ARGS, outdir=tmp_path, fmt="svg")
    svg = {p.stem: p.read_text() for p in paths}
    for text in svg.values():
        assert "coupled (10000 episodes, 0 diverged)" in text
        assert "uncoupled (10000 episodes, 3 diverged)" in text
        assert "time [s]" in text
    assert "Surprise" in svg["mc_surprise"] and "mean and 95% CI over episodes" in svg["mc_surprise"]
    assert "goal prior mean" in svg["mc_position"]
    assert "control limits" in svg["mc_control"]


def test_band_figures_survive_undefined_and_extra_conditions(tmp_path, rng):
    summary = fake_summary(rng)
    blank = copy.deepcopy(summary["conditions"]["coupled"])
    for field in FIELDS:
        blank["per_step"][field] = {"mean": None, "ci95_lo": None, "ci95_hi": None}
    summary["conditions"]["ablation"] = blank
    summary["conditions"]["short"] = {"episodes": 1, "diverged": 0, "per_step": {
        f: {"mean": [[0.0, 1.0]] * 5, "ci95_lo": [[None, None]] * 5, "ci95_hi": [[None, None]] * 5} for f in FIELDS}}
    paths = mc_band_figures(summary, **BAND_ARGS, outdir=tmp_path, fmt="pdf", dpi=72)
    assert all(p.suffix == ".pdf" and p.stat().st_size > 5000 for p in paths)


def _bad_summary(rng, edit):
    s = fake_summary(rng)
    edit(s["conditions"])
    return s


def _drop_agent(conds):
    for curve in conds["uncoupled"]["per_step"]["surprise"].values():
        for row in curve:
            row.pop()


@pytest.mark.parametrize(
    "edit,kwargs,match",
    [
        (_drop_agent, {}, "different numbers of agents"),
        (None, dict(goal_mean=(1.0,)), "goal_mean has 1 entries but the summary has 2 agents"),
        (None, dict(goal_var=(1.0, -1.0)), "goal_var must be non-negative"),
        (None, dict(fmt="jpg"), "unknown fmt 'jpg'"),
        (None, dict(u_limits=(1.0, -1.0)), "u_limits"),
        (None, dict(step_seconds=0.0), "step_seconds"),
        (lambda c: c["coupled"]["per_step"].pop("position"), {}, r"\['position'\] is missing"),
        (lambda c: c["coupled"]["per_step"]["control"].pop("ci95_hi"), {}, "no 'ci95_hi' entry"),
        (lambda c: c["coupled"]["per_step"]["control"]["mean"].pop(), {}, "different numbers of steps"),
        (lambda c: c["coupled"]["per_step"]["control"]["mean"][3].pop(), {}, "rows of different lengths"),
        (lambda c: c["coupled"]["per_step"]["control"]["mean"][3].__setitem__(0, "x"), {}, "numbers or None"),
        (lambda c: c["uncoupled"].pop("episodes"), {}, "'episodes'.*non-negative integer"),
        (lambda c: c.clear(), {}, "empty"),
    ],
)
def test_band_figures_bad_inputs_fail_before_writing(tmp_path, rng, edit, kwargs, match):
    summary = _bad_summary(rng, edit) if edit else fake_summary(rng)
    args = dict(BAND_ARGS, outdir=tmp_path / "f")
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        mc_band_figures(summary, **args)
    assert not (tmp_path / "f").exists()


def test_paired_figure_written(tmp_path, rng):
    first, second = fake_episodes(rng)
    path = paired_difference_figure(first, second, outdir=tmp_path / "figs")
    assert path == tmp_path / "figs" / "mc_paired_differences.png"
    assert path.stat().st_size > 20_000
    assert [q.name for q in (tmp_path / "figs").iterdir()] == [path.name]


def test_paired_figure_text(tmp_path, rng):
    first, second = fake_episodes(rng)
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        path = paired_difference_figure(first, second, metrics=("final_error",), outdir=tmp_path, fmt="svg")
    text = path.read_text()
    ok = np.ones(200, bool)
    ok[5] = False
    d = second["final_error"][ok, 0] - first["final_error"][ok, 0]
    half = 1.959964 * d.std(ddof=1) / np.sqrt(d.size)
    assert f"mean diff = {d.mean():.3g} [{d.mean() - half:.3g}, {d.mean() + half:.3g}]" in text
    assert f"coupled better in {100 * np.mean(d > 0):.1f}% (n = 199)" in text
    assert "uncoupled − coupled (positive: coupled better)" in text
    assert "199 of 200 episodes finite in both" in text


def test_paired_figure_degenerate(tmp_path):
    """n = 1, all-equal differences (ties), huge values and no finite pair at all draw without error."""
    ones = np.ones((4, 2))
    first = {"a": ones, "b": ones, "c": np.full((4, 2), 1e300), "finite": np.array([True, False, True, True])}
    second = {"a": ones + 2.0, "b": ones, "c": np.full((4, 2), -1e300), "finite": np.array([True, True, False, False])}
    path = paired_difference_figure(first, second, names=("x", "y"), metrics=("a", "b", "c"), outdir=tmp_path)
    assert path.stat().st_size > 10_000
    none_finite = dict(second, finite=np.zeros(4, bool))
    path = paired_difference_figure(first, none_finite, names=("x", "y"), metrics=("a",), outdir=tmp_path)
    assert path.stat().st_size > 5000


@pytest.mark.parametrize(
    "edit,kwargs,match",
    [
        (lambda f, s: s.update(final_error=s["final_error"][:, :1]), {}, "different numbers of agents"),
        (lambda f, s: s.update({m: v[:-1] for m, v in s.items()}), {}, "cannot pair|shape"),
        (lambda f, s: f.pop("mean_goal_nll"), {}, "no metric 'mean_goal_nll'"),
        (lambda f, s: s.pop("finite"), {}, "no 'finite' entry"),
        (lambda f, s: f.update(finite=np.ones((200, 2), bool)), {}, "must be 1-D"),
        (lambda f, s: f.update(final_error=np.ones(200)), {}, r"shape \(episodes=200, agents\)"),
        (None, dict(fmt="jpeg"), "unknown fmt 'jpeg'"),
        (None, dict(metrics=()), "metrics"),
        (None, dict(names=("coupled",)), "names"),
    ],
)
def test_paired_figure_bad_inputs_fail_before_writing(tmp_path, rng, edit, kwargs, match):
    first, second = fake_episodes(rng)
    if edit:
        edit(first, second)
    with pytest.raises(ValueError, match=match):
        paired_difference_figure(first, second, outdir=tmp_path / "f", **kwargs)
    assert not (tmp_path / "f").exists()
