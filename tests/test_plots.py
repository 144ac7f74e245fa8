"""Single-episode figures, condition colours and atomic saving: any conditions, any task."""

import matplotlib
import numpy as np
import pytest
from matplotlib.colors import to_hex

from carx_jax import Trajectory
from carx_jax.plots import condition_colors, paper_figures, save_figure
from carx_jax.plots import episode as episode_mod
from carx_jax.summary import Task

KEPT, STEPS = 2, 15
# Three agents; agent 2 is passive; agent 3 drives the second input.
TASK = Task(outputs=("theta 1", "theta 2", "cart x"), inputs=("torque A", "torque B"), drives=(0, None, 1),
            u_min=(-2.0, -1.0), u_max=(2.0, 1.0), step_seconds=0.25, goal_mean=(1.0, 0.0, -1.0),
            goal_var=(0.1, 0.2, 0.3))
MODEL = ("coupled_eta_2", "uncoupled_eta_2", "const_u_0.5")  # conditions with a model (prediction, surprise)
NAMES = MODEL[:2] + ("zero_control",) + MODEL[2:]  # zero_control has none
FIGS = ["observations.png", "controls.png", "goal_alignment.png", "surprise.png"]


def condition(rng, model=True, kept=KEPT, steps=STEPS):
    a = lambda w=3: rng.standard_normal((kept, steps, w))  # noqa: E731
    out = {"y": a(), "u": np.clip(a(2), -1, 1), "z": a(), "goal_nll": np.abs(a())}
    if model:
        out.update(pred_mean=a(), pred_var=np.abs(a()), surprise=a(), efe=a(7))  # efe: ignored, any width
    return out


def conditions(rng):
    return {n: condition(rng, model=n != "zero_control") for n in NAMES}


def capture(monkeypatch):
    """Records every figure paper_figures saves (the files are still written)."""
    figs = {}

    def record(fig, path):
        figs[path.stem] = fig
        return save_figure(fig, path)

    monkeypatch.setattr(episode_mod, "save_figure", record)
    return figs


def test_no_surprise_figure_without_surprise(tmp_path, rng):
    trajs = {"zero_control": condition(rng, model=False), "other": condition(rng, model=False)}
    paths = paper_figures(trajs, task=TASK, outdir=tmp_path, dpi=40)
    assert [p.name for p in paths] == FIGS[:3]
    assert sorted(q.name for q in tmp_path.iterdir()) == sorted(FIGS[:3])


def test_a_trajectory_namedtuple_works(tmp_path, rng):
    d = condition(rng)
    traj = Trajectory(**{f: d[f] if f != "u" else d["y"] for f in Trajectory._fields})  # u as wide as y
    task = Task.default(3, step_seconds=0.5)
    paths = paper_figures({"coupled": traj}, task=task, outdir=tmp_path, dpi=40)
    assert [p.name for p in paths] == FIGS


def test_files_and_panels_show_the_episode_on_the_task_time_axis(tmp_path, rng, monkeypatch):
    trajs = conditions(rng)
    figs = capture(monkeypatch)
    paths = paper_figures(trajs, task=TASK, outdir=tmp_path / "figs", episode=1, dpi=40)
    assert [p.name for p in paths] == FIGS
    assert all(p.stat().st_size > 5000 for p in paths)
    assert sorted(q.name for q in (tmp_path / "figs").iterdir()) == sorted(FIGS)  # no temporaries left
    t = (np.arange(STEPS) + 1) * TASK.step_seconds
    controls = np.array(figs["controls"].axes).reshape(len(NAMES), 3)
    for r, name in enumerate(NAMES):
        u = trajs[name]["u"][1]
        for a, j in enumerate(TASK.drives):
            ax = controls[r, a]
            if j is None:  # the passive agent's panel draws nothing but its note
                assert len(ax.lines) == 0 and "passive" in ax.texts[0].get_text()
                continue
            (step_line,) = [ln for ln in ax.lines if len(ln.get_xdata()) == STEPS]
            np.testing.assert_array_equal(step_line.get_xdata(), t)
            np.testing.assert_array_equal(step_line.get_ydata(), u[:, j])
            assert step_line.get_color() == condition_colors(NAMES)[name]
            assert ax.get_ylabel() == TASK.inputs[j]
    obs = np.array(figs["observations"].axes).reshape(len(NAMES), 3)
    for r, name in enumerate(NAMES):
        for a in range(3):
            ax = obs[r, a]
            np.testing.assert_array_equal(ax.collections[-1].get_offsets(), np.c_[t, trajs[name]["y"][1][:, a]])
            lines = [ln for ln in ax.lines if len(ln.get_xdata()) == STEPS]
            if name == "zero_control":
                assert len(lines) == 0
            else:  # the prediction made at step k is drawn at step k + 1
                (pred,) = lines
                np.testing.assert_array_equal(pred.get_xdata(), t + TASK.step_seconds)
                np.testing.assert_array_equal(pred.get_ydata(), trajs[name]["pred_mean"][1][:, a])
            goal = [ln for ln in ax.lines if len(ln.get_xdata()) == 2]
            assert goal and np.all(np.asarray(goal[0].get_ydata()) == TASK.goal_mean[a])
    rows = [ax.get_title().split(" — ")[0] for ax in figs["surprise"].axes[::3]]
    assert rows == list(MODEL)


@pytest.mark.slow
def test_texts_name_the_task_and_conditions(tmp_path, rng):
    with matplotlib.rc_context({"svg.fonttype": "none"}):  # keep text as text
        paths = paper_figures(conditions(rng), task=TASK, outdir=tmp_path, fmt="svg")
    svg = {p.stem: p.read_text() for p in paths}
    for stem, text in svg.items():
        assert "mass" not in text and "time [s]" in text
        for a, out in enumerate(TASK.outputs):
            assert f"agent {a + 1} ({out})" in text
        for name in MODEL:
            assert f"{name} — agent 1 (theta 1)" in text
        assert ("zero_control — agent 1" in text) == (stem != "surprise")
    assert "one-step prediction (±1 sd)" in svg["observations"] and "goal prior (±1 sd)" in svg["observations"]
    assert "torque A" in svg["controls"] and "torque B" in svg["controls"]
    assert "agent 2 is passive" in svg["controls"]
    assert "episode 0" in svg["surprise"]


@pytest.mark.parametrize(
    "edit,kwargs,match",
    [
        (None, dict(episode=5), "valid range is 0..1"),
        (None, dict(episode=-1), "out of range"),
        (None, dict(fmt="jpg"), "jpg"),
        (None, dict(dpi=0), "dpi"),
        (lambda t: t.clear(), {}, "empty"),
        (lambda t: t["zero_control"].pop("y"), {}, "no field 'y'"),
        (lambda t: t["coupled_eta_2"].pop("pred_mean"), {}, "pred_var but no pred_mean"),
        (lambda t: t["coupled_eta_2"].update(u=np.zeros((KEPT, STEPS, 3))), {}, "width 3 but the task has 2 inputs"),
        (lambda t: t["coupled_eta_2"].update(y=np.zeros((KEPT, STEPS, 2))), {}, "width 2 but the task has 3 outputs"),
        (lambda t: t["coupled_eta_2"].update(surprise=np.zeros((KEPT, STEPS - 1, 3))), {},
         r"differ in \(kept, steps\)"),
        (lambda t: t["coupled_eta_2"].update(goal_nll=np.zeros((STEPS, 3))), {}, r"must be \(kept, steps, width\)"),
        (lambda t: t["coupled_eta_2"].update(goal_nll=[["x"]]), {}, "not numeric"),
        (None, dict(task=Task.default(2)), "width 3 but the task has 2 outputs"),
        (None, dict(task="theta"), "must be a carx_jax.summary.Task"),
        (None, dict(task=TASK.__class__(**{**TASK.__dict__, "goal_var": (1.0, -1.0, 1.0)})), "goal_var"),
    ],
)
def test_bad_inputs_fail_before_writing(tmp_path, rng, edit, kwargs, match):
    trajs = conditions(rng)
    if edit:
        edit(trajs)
    args = dict(task=TASK, outdir=tmp_path / "f")
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        paper_figures(trajs, **args)
    assert not (tmp_path / "f").exists()


# ----------------------------------------------------------------------------- colours and saving

GOAL = {to_hex("tab:green"), to_hex("#98df8a")}  # the goal's green and its light shade


@pytest.mark.parametrize("n", [4, 12])
def test_condition_colors_distinct_and_never_green(n):
    names = [f"cond_{i}_x" for i in range(n)]
    colors = condition_colors(names)
    assert list(colors) == names
    hexes = [to_hex(c) for c in colors.values()]
    assert len(set(hexes)) == n
    assert not set(hexes) & GOAL
    assert condition_colors(names) == colors  # deterministic


def test_condition_colors_keep_the_paper_colours():
    colors = condition_colors(["zero", "uncoupled", "pid_1", "coupled"])
    assert to_hex(colors["coupled"]) == to_hex("tab:blue")
    assert to_hex(colors["uncoupled"]) == to_hex("tab:orange")
    others = {to_hex(colors["zero"]), to_hex(colors["pid_1"])}
    assert len(others) == 2 and not others & ({to_hex("tab:blue"), to_hex("tab:orange")} | GOAL)
    with pytest.raises(ValueError, match="non-empty strings"):
        condition_colors(["a", ""])


def test_save_figure_is_atomic(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 2), dpi=30)
    fig.subplots().plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "sub" / "a.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    before = path.read_bytes()

    def broken(*args, **kwargs):
        raise RuntimeError("renderer died")

    fig.savefig = broken
    with pytest.raises(RuntimeError, match="renderer died"):
        save_figure(fig, path)
    assert path.read_bytes() == before  # the earlier file is untouched
    assert [q.name for q in path.parent.iterdir()] == ["a.png"]  # and no temporary is left
    with pytest.raises(ValueError, match="unsupported figure format 'jpg'"):
        save_figure(fig, tmp_path / "a.jpg")
