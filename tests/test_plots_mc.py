"""Monte Carlo figures: per-step bands from a Summary, and per-episode paired differences."""

import dataclasses

import matplotlib
import numpy as np
import pytest

from carx_jax.plots import bands as bands_mod
from carx_jax.plots import condition_colors, mc_band_figures, paired_difference_figures, save_figure
from carx_jax.summary import AgentSummary, ConditionSummary, Curve, MeanCI, Summary, SummaryError, Task

T = 30
TASK = Task(outputs=("theta 1", "theta 2", "cart x"), inputs=("torque A", "torque B"), drives=(0, None, 1),
            u_min=(-2.0, -1.0), u_max=(2.0, 1.0), step_seconds=0.5, goal_mean=(1.0, 0.0, -1.0),
            goal_var=(0.04, 0.09, 0.16))
A = len(TASK.outputs)
# name -> (controller, episodes, diverged, fields beyond goal_nll/position/control)
CONDS = {
    "coupled_eta_2": ("arx_efe", 500, 0, ("surprise", "efe")),
    "uncoupled_eta_2": ("arx_efe", 500, 3, ("surprise",)),
    "zero_control": ("zero", 500, 0, ()),
    "const_u_0.5": ("constant", 480, 1, ()),
}
BAND_FILES = ["mc_surprise.png", "mc_goal_alignment.png", "mc_position.png", "mc_control.png", "mc_efe.png"]


def curve(rng, width, level):
    """A (T, width) mean with a symmetric band that narrows over time."""
    t = np.arange(1, T + 1)[:, None]
    mean = level + 2.0 * np.exp(-t / 5.0) + 0.05 * rng.standard_normal((T, width))
    half = 0.3 / np.sqrt(t) * np.ones((1, width))
    return Curve(mean, mean - half, mean + half)


def fake_summary(rng, task=TASK):
    conds = {}
    for i, (name, (controller, episodes, diverged, extra)) in enumerate(CONDS.items()):
        per_step = {f: curve(rng, A, i) for f in ("goal_nll", "position") + extra}
        per_step["control"] = curve(rng, len(task.inputs) if task else A, 0.1 * i)
        agents = tuple(AgentSummary(a, {"mean_goal_nll": MeanCI(1.0, 0.1, (0.8, 1.2), episodes - diverged)})
                       for a in range(A))
        conds[name] = ConditionSummary(controller, episodes, diverged, agents, per_step)
    return Summary({}, conds, reference="coupled_eta_2", task=task)


def capture(monkeypatch):
    figs = {}

    def record(fig, path):
        figs[path.stem] = fig
        return save_figure(fig, path)

    monkeypatch.setattr(bands_mod, "save_figure", record)
    return figs


def test_band_files_and_panels(tmp_path, rng, monkeypatch):
    summary = fake_summary(rng)
    figs = capture(monkeypatch)
    paths = mc_band_figures(summary, outdir=tmp_path / "figs", dpi=40)
    assert [p.name for p in paths] == BAND_FILES
    assert all(p.stat().st_size > 5000 for p in paths)
    assert sorted(q.name for q in (tmp_path / "figs").iterdir()) == sorted(BAND_FILES)  # no temporaries left
    t = (np.arange(T) + 1) * TASK.step_seconds
    colors = condition_colors(list(CONDS))

    def mean_lines(ax):
        return {ln.get_color(): ln for ln in ax.lines if len(ln.get_xdata()) == T}

    for stem, field in (("mc_control", "control"), ("mc_position", "position"), ("mc_surprise", "surprise")):
        axes = figs[stem].axes
        assert len(axes) == A
        for a, ax in enumerate(axes):
            col = TASK.drives[a] if field == "control" else a
            lines = mean_lines(ax)
            if col is None:
                assert lines == {} and "passive" in ax.texts[0].get_text()
                continue
            have = [n for n, c in summary.conditions.items() if field in c.per_step]
            assert set(lines) == {colors[n] for n in have}  # every condition with the field, and no other
            for n in have:
                want = summary.conditions[n].per_step[field].mean[:, col]
                np.testing.assert_array_equal(lines[colors[n]].get_xdata(), t)
                np.testing.assert_array_equal(lines[colors[n]].get_ydata(), want)
            flat = [np.asarray(ln.get_ydata()) for ln in ax.lines if len(ln.get_xdata()) == 2]
            if field == "position":
                assert any(np.all(y == TASK.goal_mean[a]) for y in flat)
            if field == "control":
                for v in (TASK.u_min[col], TASK.u_max[col]):
                    assert any(np.all(y == v) for y in flat)


def test_band_texts_name_the_task_and_conditions(tmp_path, rng):
    with matplotlib.rc_context({"svg.fonttype": "none"}):  # keep text as text
        paths = mc_band_figures(fake_summary(rng), outdir=tmp_path, fmt="svg")
    svg = {p.stem: p.read_text() for p in paths}
    for text in svg.values():
        assert "mass" not in text and "time [s]" in text and "mean and 95% CI over episodes" in text
        for a, out in enumerate(TASK.outputs):
            assert f"agent {a + 1} ({out})" in text
    for name, (controller, episodes, diverged, extra) in CONDS.items():
        label = f"{name} ({controller}, {episodes} episodes, {diverged} diverged)"
        for stem in ("mc_goal_alignment", "mc_position", "mc_control"):
            assert label in svg[stem]
        assert (label in svg["mc_surprise"]) == ("surprise" in extra)
        assert (label in svg["mc_efe"]) == ("efe" in extra)
    assert "Surprise" in svg["mc_surprise"] and "goal prior mean" in svg["mc_position"]
    assert "agent 1 (theta 1): torque A" in svg["mc_control"] and "agent 3 (cart x): torque B" in svg["mc_control"]
    assert "agent 2 is passive" in svg["mc_control"] and "input limits" in svg["mc_control"]


@pytest.mark.slow
def test_band_figures_from_json_and_without_task(tmp_path, rng):
    summary = fake_summary(rng)
    paths = mc_band_figures(summary.to_json(), outdir=tmp_path / "json", dpi=30)  # summary.json's mapping
    assert [p.name for p in paths] == BAND_FILES
    old = fake_summary(rng, task=None)  # format 1: no task
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        paths = mc_band_figures(old, outdir=tmp_path / "old", fmt="svg")
    text = paths[BAND_FILES.index("mc_control.png")].read_text()
    assert "agent 3 (output 3): input 3" in text and ">step<" in text and "time [s]" not in text


@pytest.mark.slow
def test_band_figures_survive_undefined_values(tmp_path, rng):
    summary = fake_summary(rng)
    c = summary.conditions["coupled_eta_2"].per_step
    c["surprise"].mean[0, 0] = np.nan  # one entry
    c["surprise"].ci95_lo[0] = np.nan  # a whole row
    c["goal_nll"].mean[10:, 1] = np.nan
    c["goal_nll"].mean[13, 1] = 0.5  # a lone defined point
    c["position"].ci95_hi[:] = np.nan  # no band at all
    summary.conditions["short_one"] = ConditionSummary("zero", 1, 0, summary.conditions["zero_control"].agents, {
        f: Curve(np.zeros((5, w)), np.full((5, w), np.nan), np.full((5, w), np.nan))
        for f, w in (("goal_nll", A), ("control", 2))})
    summary.conditions["no_steps"] = dataclasses.replace(  # a curve of no steps draws nothing
        summary.conditions["zero_control"], per_step={"position": Curve(*(np.zeros((0, 0)),) * 3)})
    paths = mc_band_figures(summary, outdir=tmp_path, fmt="pdf", dpi=40)
    assert [p.name for p in paths] == [n.replace(".png", ".pdf") for n in BAND_FILES]
    assert all(p.stat().st_size > 5000 for p in paths)


def _set(field, name="zero_control", **arrays):
    def edit(s):
        c = s.conditions[name].per_step[field]
        keys = ("mean", "ci95_lo", "ci95_hi")
        s.conditions[name].per_step[field] = Curve(**{k: arrays.get(k, getattr(c, k)) for k in keys})
    return edit


@pytest.mark.parametrize(
    "edit,kwargs,match",
    [
        (None, dict(fmt="jpg"), "unknown fmt 'jpg'"),
        (None, dict(dpi=-3), "dpi"),
        (_set("control", mean=np.zeros((T, 3)), ci95_lo=np.zeros((T, 3)), ci95_hi=np.zeros((T, 3))), {},
         r"per_step\['control'\] has width 3 but the task has 2 inputs"),
        (_set("goal_nll", mean=np.zeros((T, 2)), ci95_lo=np.zeros((T, 2)), ci95_hi=np.zeros((T, 2))), {},
         "width 2 but the task has 3 outputs"),
        (_set("position", ci95_hi=np.zeros((T - 1, A))), {}, "of one shape"),
        (lambda s: s.conditions["zero_control"].per_step.__setitem__("x", [[1.0]]), {},
         "must be a carx_jax.summary.Curve"),
        (lambda s: s.conditions.clear(), {}, "no conditions"),
        (lambda s: s.conditions.__setitem__("z", dataclasses.replace(s.conditions["zero_control"], agents=())), {},
         "different numbers of agents"),
        (lambda s: object.__setattr__(s, "task", dataclasses.replace(TASK, goal_var=(1.0, -1.0, 1.0))), {}, "goal_var"),
        (lambda s: object.__setattr__(s, "task", dataclasses.replace(TASK, step_seconds=0.0)), {}, "step_seconds"),
        (lambda s: object.__setattr__(s, "task", Task.default(2)), {}, "task has 2 outputs .* has 3 agents"),
    ],
)
def test_band_figures_bad_inputs_fail_before_writing(tmp_path, rng, edit, kwargs, match):
    summary = fake_summary(rng)
    if edit:
        edit(summary)
    with pytest.raises(ValueError, match=match):
        mc_band_figures(summary, outdir=tmp_path / "f", **kwargs)
    assert not (tmp_path / "f").exists()


def test_band_figures_refuse_what_is_not_a_summary(tmp_path):
    with pytest.raises(ValueError, match="must be a carx_jax.summary.Summary"):
        mc_band_figures([1, 2], outdir=tmp_path / "f")
    with pytest.raises(SummaryError, match="conditions is empty"):
        mc_band_figures({"conditions": {}}, outdir=tmp_path / "f")
    assert not (tmp_path / "f").exists()


# ----------------------------------------------------------------------------- paired differences

E = 200
REF = "coupled_eta_2"
METRICS = ("mean_surprise", "mean_goal_nll", "final_error", "control_effort")


def fake_episodes(rng, lacks=(), shift=0.3):
    first = {m: np.abs(rng.standard_normal((E, A))) for m in METRICS}
    first["finite"] = np.ones(E, bool)
    second = {m: v + shift + 0.5 * rng.standard_normal(v.shape) for m, v in first.items() if m != "finite"}
    second["finite"] = np.ones(E, bool)
    second["finite"][5] = False  # a diverged episode: its values must not count
    second["mean_surprise"][5] = np.inf
    for m in lacks:
        second.pop(m)
    return first, second


def test_one_other_condition_keeps_the_readme_name(tmp_path, rng):
    first, second = fake_episodes(rng)
    paths = paired_difference_figures(first, {"uncoupled_eta_2": second}, reference_name=REF,
                                      outdir=tmp_path / "figs", dpi=40)
    assert paths == [tmp_path / "figs" / "mc_paired_differences.png"]
    assert paths[0].stat().st_size > 10_000
    assert [q.name for q in (tmp_path / "figs").iterdir()] == ["mc_paired_differences.png"]


def test_several_others_one_file_each_with_the_metrics_both_have(tmp_path, rng):
    first, second = fake_episodes(rng)
    _, zero = fake_episodes(rng, lacks=("mean_surprise",))
    others = {"uncoupled_eta_2": second, "zero_control": zero, "u=0.5 / const": second}
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        paths = paired_difference_figures(first, others, reference_name=REF, outdir=tmp_path, fmt="svg", task=TASK)
    assert [p.name for p in paths] == ["mc_paired_uncoupled_eta_2.svg", "mc_paired_zero_control.svg",
                                       "mc_paired_u_0.5___const.svg"]
    svg = [p.read_text() for p in paths]
    for name, text in zip(others, svg, strict=True):
        assert f"{name} − {REF} (positive: {REF} better)" in text
        assert "199 of 200 episodes finite in both" in text
        assert "mass" not in text and "mean_goal_nll — agent 3 (cart x)" in text
        assert "agent 2 is passive" in text  # control_effort of the passive agent
    assert "mean_surprise — agent 1" in svg[0] and "mean_surprise" not in svg[1]


def test_paired_numbers_match_an_independent_computation(tmp_path, rng):
    first, second = fake_episodes(rng)
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        (path,) = paired_difference_figures(first, {"zero_control": second}, reference_name=REF,
                                            metrics=("final_error",), outdir=tmp_path, fmt="svg")
    text = path.read_text()
    ok = np.ones(E, bool)
    ok[5] = False
    for a in range(A):
        d = second["final_error"][ok, a] - first["final_error"][ok, a]
        half = 1.959964 * d.std(ddof=1) / np.sqrt(d.size)
        assert f"mean diff = {d.mean():.3g} [{d.mean() - half:.3g}, {d.mean() + half:.3g}]" in text
        assert f"{REF} better in {100 * np.mean(d > 0):.1f}% (n = 199)" in text
    assert "mean_goal_nll" not in text


def test_paired_degenerate_values_draw(tmp_path):
    """n = 1, all-equal differences (ties), huge values and no finite pair at all draw without error."""
    ones = np.ones((4, 2))
    first = {"a": ones, "b": ones, "c": np.full((4, 2), 1e300), "finite": np.array([True, False, True, True])}
    second = {"a": ones + 2.0, "b": ones, "c": np.full((4, 2), -1e300), "finite": np.array([True, True, False, False])}
    (path,) = paired_difference_figures(first, {"y": second}, reference_name="x", metrics=("a", "b", "c"),
                                        outdir=tmp_path, dpi=40)
    assert path.stat().st_size > 10_000
    none_finite = dict(second, finite=np.zeros(4, bool))
    (path,) = paired_difference_figures(first, {"y": none_finite}, reference_name="x", metrics=("a",),
                                        outdir=tmp_path, dpi=40)
    assert path.stat().st_size > 3000


@pytest.mark.parametrize(
    "edit,kwargs,match",
    [
        (lambda f, s: s.update(final_error=s["final_error"][:, :1]), {}, "different numbers of agents"),
        (lambda f, s: s.update({m: v[:-1] for m, v in s.items()}), {}, "cannot pair|shape"),
        (lambda f, s: s.pop("finite"), {}, "no 'finite' entry"),
        (lambda f, s: f.update(finite=np.ones((E, 2), bool)), {}, "must be 1-D"),
        (lambda f, s: f.update(final_error=np.ones(E)), {}, r"shape \(episodes=200, agents\)"),
        (lambda f, s: [s.pop(m) for m in METRICS], {}, "none of the metrics"),
        (None, dict(fmt="jpeg"), "unknown fmt 'jpeg'"),
        (None, dict(dpi="high"), "dpi"),
        (None, dict(metrics=()), "metrics"),
        (None, dict(metrics=("final_error", "final_error")), "duplicates"),
        (None, dict(metrics=("final_error", "settle_time")), "no pair has the metric 'settle_time'"),
        (None, dict(reference_name=""), "reference_name"),
        (None, dict(reference_name="other_one"), "is among others"),
        (None, dict(task=Task.default(2)), "task has 2 outputs"),
    ],
)
def test_paired_bad_inputs_fail_before_writing(tmp_path, rng, edit, kwargs, match):
    first, second = fake_episodes(rng)
    if edit:
        edit(first, second)
    args = dict(reference_name=REF, outdir=tmp_path / "f")
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        paired_difference_figures(first, {"other_one": second}, **args)
    assert not (tmp_path / "f").exists()


def test_paired_refuses_names_that_share_a_file(tmp_path, rng):
    first, second = fake_episodes(rng)
    with pytest.raises(ValueError, match=r"would all be written to mc_paired_a_b.png"):
        paired_difference_figures(first, {"a b": second, "a_b": second}, reference_name=REF, outdir=tmp_path / "f")
    with pytest.raises(ValueError, match="non-empty mapping"):
        paired_difference_figures(first, {}, reference_name=REF, outdir=tmp_path / "f")
    assert not (tmp_path / "f").exists()
