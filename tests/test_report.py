"""carx-jax-report: sweep.csv and plots from a (synthetic) Hydra multirun folder."""

import csv
import dataclasses
import json
import subprocess
import sys

import pytest
from sweep_builder import (CONDITIONS, HALF, METRICS, PAIRED, PAIRED_HALF, TASK, make_summary, paired_value,
                           set_path, settled_share, value, write_job)

from carx_jax import report
from carx_jax.report import figures, jobs, swept, table
from carx_jax.summary import Task

NOISES = ("1.0e-06", "1.0e-04", "1.0e-02")  # as written on the command line
INTEGRATORS = ("euler", "verlet")
ENV = {"carx_jax": "0.1.0", "jax": "0.4.30", "jaxlib": "0.4.30", "numpy": "2.0.0", "python": "3.11.9",
       "devices": ["cpu:0"], "x64": True, "git_commit": "abc123"}
NAMES = list(CONDITIONS)
REF = NAMES[0]

#: The preferred order of common.md, then the others (mean_efe) sorted.
METRIC_ORDER = ["mean_surprise", "mean_goal_nll", "final_position", "final_error", "final_control",
                "control_effort", "settle_step", "mean_efe"]
CONDITION_COLUMNS = ["condition", "controller", "agent", "episodes", "diverged"]
STAT_COLUMNS = [c for m in METRIC_ORDER for c in (m, f"{m}_lo", f"{m}_hi")]
STAT_COLUMNS += ["settled_share", "settled_lo", "settled_hi", "settle_step_median", "reference"]
PAIRED_COLUMNS = [f"paired_{m}_{s}" for m in PAIRED
                  for s in ("diff", "diff_lo", "diff_hi", "share_first_better", "wilcoxon_p", "sign_p")]
ALL_STATS = CONDITION_COLUMNS + STAT_COLUMNS + PAIRED_COLUMNS


def composed_config(noise: str, integrator: str) -> dict:
    """The .hydra/config.yaml of a job: the swept values at their paths, typed."""
    config = {"seed": 0, "mc": {"chunk_size": 100}}
    set_path(config, "plant.obs_noise_var", float(noise))
    set_path(config, "plant.integrator", integrator)
    set_path(config, "agent.memory_y", 2)
    set_path(config, "agent.eta", 1.0)
    return config


def make_sweep(root, integrators=INTEGRATORS):
    """3 noise levels x 2 integrators (jobs 0-5, four conditions each); job 6 has no summary.json,
    job 7 a malformed one, job 8 an error.json."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "multirun.yaml").write_text("hydra: {}\n")
    job = 0
    for integ in integrators:
        for noise in NOISES:
            overrides = [f"plant.obs_noise_var={noise}", f"plant.integrator={integ}", "+sweep=noise",
                         "mc.chunk_size=100", "agent=arx_efe", "agent.memory_y=2", "hydra.verbose=true"]
            summary = make_summary(job, null_ci=(REF, 1) if job == 2 else None)
            write_job(root, str(job), overrides, summary, composed_config(noise, integ), env=ENV)
            job += 1
    write_job(root, str(job), ["plant.obs_noise_var=-1", "plant.integrator=euler", "+sweep=noise"])
    bad = write_job(root, str(job + 1), ["plant.obs_noise_var=0.5", "plant.integrator=euler"],
                    make_summary(job + 1), composed_config("0.5", "euler"))
    data = json.loads((bad / "summary.json").read_text())
    data["conditions"]["zero_u"]["episodes"] = -3
    (bad / "summary.json").write_text(json.dumps(data))
    err = write_job(root, str(job + 2), ["plant.obs_noise_var=0.25", "plant.integrator=euler"])
    (err / "error.json").write_text(json.dumps({"error": "agent.eta = -1.0: must be >= 0", "type": "ConfigError"}))
    return root


def read_csv(path):
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        return header, [dict(zip(header, r)) for r in reader]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = make_sweep(tmp_path_factory.mktemp("multirun"))
    result = report.write_report(root)
    header, rows = read_csv(root / "sweep.csv")
    return root, result, header, rows


def cell(rows, job, condition, agent, column):
    (row,) = [r for r in rows if r["job"] == job and r["condition"] == condition and r["agent"] == agent]
    return row[column]


def test_csv_header(sweep):
    _, _, header, _ = sweep
    # Swept keys in order of appearance; +sweep, mc.* and hydra.* are left out; "agent=..."
    # (a config group) would clash with the agent column and is renamed.
    assert header == ["job", "status", "plant.obs_noise_var", "plant.integrator", "override:agent",
                      "agent.memory_y"] + ALL_STATS


def test_row_count_and_order(sweep):
    _, result, _, rows = sweep
    assert len(rows) == 6 * 4 * 2 + 3
    assert (result["jobs"], result["ok"], result["failed"]) == (9, 6, 3)
    assert [r["job"] for r in rows[:8]] == ["0"] * 8
    assert [(r["condition"], r["agent"]) for r in rows[:8]] == [(c, a) for c in NAMES for a in ("0", "1")]
    assert [r["job"] for r in rows[:48]][::8] == ["0", "1", "2", "3", "4", "5"]
    assert [r["job"] for r in rows[48:]] == ["6", "7", "8"]


def test_cell_values(sweep):
    _, _, _, rows = sweep
    for c, name in enumerate(NAMES):
        for m in METRICS:
            for a in (0, 1):
                got = cell(rows, "4", name, str(a), m)
                if CONDITIONS[name] != "arx_efe" and m in ("mean_surprise", "mean_efe"):
                    assert got == ""  # a metric the condition does not record
                    assert cell(rows, "4", name, str(a), f"{m}_hi") == ""
                else:
                    v = value(4, c, a, m)
                    assert got == repr(v)
                    assert cell(rows, "4", name, str(a), f"{m}_lo") == repr(v - HALF)
                    assert cell(rows, "4", name, str(a), f"{m}_hi") == repr(v + HALF)
        assert cell(rows, "4", name, "1", "controller") == CONDITIONS[name]
        assert cell(rows, "4", name, "1", "diverged") == str(c % 2)
        assert cell(rows, "4", name, "1", "reference") == REF
    assert cell(rows, "4", "zero_u", "1", "episodes") == "20"
    assert cell(rows, "4", "zero_u", "1", "settled_share") == repr(settled_share(1))
    assert cell(rows, "4", "zero_u", "1", "settle_step_median") == "31.0"


def test_swept_values_typed_from_config_yaml(sweep):
    _, _, _, rows = sweep
    # config.yaml holds the float 0.0001 (written 1.0e-04): repr precision, not the override's text.
    assert cell(rows, "4", "zero_u", "1", "plant.obs_noise_var") == repr(1e-4) == "0.0001"
    assert cell(rows, "4", "zero_u", "1", "plant.integrator") == "verlet"
    assert cell(rows, "4", "zero_u", "1", "agent.memory_y") == "2"
    # A config group: config.yaml has the composed mapping at "agent"; the value is the choice's name.
    assert cell(rows, "4", "zero_u", "1", "override:agent") == "arx_efe"
    (failed,) = [r for r in rows if r["job"] == "6"]
    assert failed["plant.obs_noise_var"] == "-1"  # no config.yaml: the override's text, read as YAML


def test_none_ci_is_empty(sweep):
    _, _, _, rows = sweep
    assert cell(rows, "2", REF, "1", "mean_goal_nll") == repr(value(2, 0, 1, "mean_goal_nll"))
    assert cell(rows, "2", REF, "1", "mean_goal_nll_lo") == ""
    assert cell(rows, "2", REF, "1", "mean_goal_nll_hi") == ""
    assert cell(rows, "2", "uncoupled_efe", "1", "mean_goal_nll_lo") == repr(value(2, 1, 1, "mean_goal_nll") - HALF)


def test_paired_columns_on_the_compared_condition_only(sweep):
    _, _, _, rows = sweep
    for c, name in enumerate(NAMES[1:], start=1):
        for m in PAIRED:
            got = cell(rows, "3", name, "1", f"paired_{m}_diff")
            if m == "mean_surprise" and CONDITIONS[name] != "arx_efe":
                assert got == ""  # the pair lacks a metric one of its conditions lacks
                continue
            d = paired_value(3, c, 1, m)
            assert got == repr(d)
            assert cell(rows, "3", name, "1", f"paired_{m}_diff_lo") == repr(d - PAIRED_HALF)
            assert cell(rows, "3", name, "1", f"paired_{m}_diff_hi") == repr(d + PAIRED_HALF)
            assert cell(rows, "3", name, "1", f"paired_{m}_share_first_better") == "0.75"
            assert cell(rows, "3", name, "1", f"paired_{m}_sign_p") == "0.01"
            assert cell(rows, "3", name, "1", f"paired_{m}_wilcoxon_p") == ""  # None
            assert cell(rows, "3", name, "0", f"paired_{m}_wilcoxon_p") == "0.02"
    # The reference's own rows leave the paired columns empty.
    for r in rows:
        if r["condition"] == REF:
            assert all(r[c] == "" for c in PAIRED_COLUMNS)


def test_failed_jobs(sweep):
    _, result, _, rows = sweep
    failed = {r["job"]: r for r in rows if r["status"] == "failed"}
    assert sorted(failed) == ["6", "7", "8"]
    assert all(r[c] == "" for r in failed.values() for c in ALL_STATS)
    assert (failed["6"]["plant.obs_noise_var"], failed["6"]["plant.integrator"]) == ("-1", "euler")
    assert failed["7"]["plant.obs_noise_var"] == "0.5"
    assert {r["status"] for r in rows if r["job"] not in failed} == {"ok"}
    f6, f7, f8 = result["failures"]
    assert f6 == "job 6 (plant.obs_noise_var=-1, plant.integrator=euler): no summary.json (failed or unfinished)"
    # The malformed summary.json: the SummaryError message, naming the file and the field.
    assert f7.startswith("job 7 (plant.obs_noise_var=0.5, plant.integrator=euler): ")
    assert str(result["csv"].parent / "7" / "summary.json") in f7
    assert "summary.conditions.zero_u.episodes must be a non-negative integer, got -3" in f7
    assert f8 == "job 8 (plant.obs_noise_var=0.25, plant.integrator=euler): failed: agent.eta = -1.0: must be >= 0"


def test_plots_for_keys_with_two_or_more_values(sweep):
    root, result, _, _ = sweep
    stats = ["mean_surprise", "mean_goal_nll", "final_error", "control_effort", "settled_share"]
    names = {f"{s}__{k}.png" for s in stats + [f"paired_{m}" for m in PAIRED]
             for k in ("plant.obs_noise_var", "plant.integrator")}
    # Constant keys (agent.memory_y, agent) get no plot.
    assert {p.name for p in (root / "plots").iterdir()} == names
    assert sorted(p.name for p in result["plots"]) == sorted(names)
    for p in result["plots"]:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert p.stat().st_size > 5000


@pytest.fixture(scope="module")
def drawn(sweep):
    """The sweep's figures, by file name (drawn again, not saved)."""
    root = sweep[0]
    js = jobs.load_jobs(root)
    rows, lay = table.rows(js)
    return dict(figures.figures(js, rows, lay))


def legend(fig):
    """label -> colour of the lines in a figure's legend (last panel)."""
    ax = fig.axes[-1]
    handles, labels = ax.get_legend_handles_labels()
    return {lab: h.lines[0].get_color() for h, lab in zip(handles, labels)}


def test_lines_per_condition_with_stable_colours(drawn):
    fig = drawn["mean_goal_nll__plant.obs_noise_var.png"]
    # 4 conditions x 2 integrators = 8 lines, the most one panel takes.
    lines = legend(fig)
    assert sorted(lines) == sorted(f"{c}, plant.integrator={i}" for c in NAMES for i in INTEGRATORS)
    colours = {c: {lines[f"{c}, plant.integrator={i}"] for i in INTEGRATORS} for c in NAMES}
    assert all(len(v) == 1 for v in colours.values())  # one colour per condition
    assert len({v.pop() for v in colours.values()}) == 4
    other = legend(drawn["control_effort__plant.obs_noise_var.png"])
    assert other == lines  # the same labels and colours in another plot
    # Panels are titled by the task's outputs; the numeric key is on a log axis (1e-6 .. 1e-2).
    assert [ax.get_title() for ax in fig.axes] == list(TASK.outputs)
    assert fig.axes[0].get_xscale() == "log"


def test_too_many_lines_keep_the_most_common_combination(drawn):
    # 4 conditions x 3 noise levels = 12 lines > 8: only the first most common noise level stays.
    fig = drawn["mean_goal_nll__plant.integrator.png"]
    assert "only jobs with plant.obs_noise_var=1e-06 (most common values)" in fig.texts[0].get_text()
    assert sorted(legend(fig)) == sorted(NAMES)
    # A categorical axis: the integrators as tick labels.
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == list(INTEGRATORS)


def test_paired_plots_one_line_per_pair(drawn):
    pairs = legend(drawn["paired_mean_goal_nll__plant.obs_noise_var.png"])
    # 3 pairs x 2 integrators = 6 lines: nothing cut.
    assert sorted(pairs) == sorted(f"{c} - {REF}, plant.integrator={i}" for c in NAMES[1:] for i in INTEGRATORS)
    # Only one pair has the surprise: 1 x 3 noise levels = 3 lines, no cut against the integrator.
    surprise = drawn["paired_mean_surprise__plant.integrator.png"]
    assert sorted(legend(surprise)) == sorted(f"uncoupled_efe - {REF}, plant.obs_noise_var={swept.text(float(n))}"
                                              for n in NOISES)
    assert "most common" not in surprise.texts[0].get_text()
    assert f"> 0: {REF} better" in surprise.texts[0].get_text()
    colours = legend(drawn["mean_goal_nll__plant.obs_noise_var.png"])
    assert pairs[f"zero_u - {REF}, plant.integrator=euler"] == colours["zero_u, plant.integrator=euler"]


def test_no_temporary_files_left(sweep):
    root, _, _, _ = sweep
    leftovers = [p.name for d in (root, root / "plots") for p in d.iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_same_environment_no_warning(sweep):
    _, result, _, _ = sweep
    assert result["warnings"] == []


def test_aggregate_returns_typed_rows(sweep):
    root, _, header, _ = sweep
    rows = report.aggregate(root)
    assert len(rows) == 51
    assert list(rows[0]) == header
    r = next(r for r in rows if r["job"] == "1" and r["condition"] == REF and r["agent"] == 0)
    assert r["mean_surprise"] == value(1, 0, 0, "mean_surprise")
    assert r["mean_goal_nll_lo"] == value(1, 0, 0, "mean_goal_nll") - HALF
    assert r["plant.obs_noise_var"] == 1e-4 and r["agent.memory_y"] == 2 and r["episodes"] == 20
    assert type(r["agent.memory_y"]) is int and type(r["plant.obs_noise_var"]) is float
    assert rows[-1]["status"] == "failed" and rows[-1]["mean_surprise"] is None


def test_one_condition_no_task_no_pair(tmp_path):
    """A summary with one condition, without surprise, task or pair: its columns only."""
    root = tmp_path / "m"
    for k, steps in enumerate((30, 60)):
        write_job(root, str(k), [f"steps={steps}"], make_summary(k, {"zero": "zero"}, paired=False, task=None))
    result = report.write_report(root)
    header, rows = read_csv(root / "sweep.csv")
    assert "mean_surprise" not in header and "mean_efe" not in header
    assert not any(c.startswith("paired_") for c in header)
    assert header[-1] == "reference"
    assert [(r["job"], r["steps"], r["condition"], r["reference"]) for r in rows][::2] == [
        ("0", "30", "zero", ""), ("1", "60", "zero", "")]
    js = jobs.load_jobs(root)
    figs = dict(figures.figures(js, *table.rows(js)))
    assert sorted(figs) == sorted(p.name for p in result["plots"])
    fig = figs["mean_goal_nll__steps.png"]
    assert [ax.get_title() for ax in fig.axes] == ["agent 1", "agent 2"]  # no task in the summary
    assert fig.axes[0].get_xscale() == "linear"  # 30 .. 60: not > 50x


def test_passive_agent_has_no_control_cells(tmp_path):
    root = tmp_path / "m"
    task = Task(TASK.outputs, TASK.inputs, (0, None), TASK.u_min, TASK.u_max, TASK.step_seconds,
                TASK.goal_mean, TASK.goal_var)
    write_job(root, "0", ["a=1"], make_summary(0, task=task))
    rows = report.aggregate(root)
    passive = [r for r in rows if r["agent"] == 1]
    active = [r for r in rows if r["agent"] == 0]
    assert all(r["control_effort"] is None and r["final_control_hi"] is None for r in passive)
    assert all(r["paired_control_effort_diff"] is None for r in passive)
    assert all(r["control_effort"] is not None for r in active)


@pytest.mark.slow
def test_typed_values_of_every_kind(tmp_path):
    """float, int, str and list values from config.yaml; the override text where config.yaml lacks the key."""
    root = tmp_path / "m"
    # (override text, value in config.yaml) per key: the composed config decides the type
    # (a float field set with "1" holds 1.0; a string field set with "007" holds "007").
    jobs_ = [{"agent.eta": ("1e-05", 1e-05), "steps": ("30", 30), "plant.tag": ("007", "007"),
              "agent.goal_mean": ("[1,2.5]", [1.0, 2.5])},
             {"agent.eta": ("1", 1.0), "steps": ("60", 60), "plant.tag": ("verlet", "verlet"),
              "agent.goal_mean": ("[3,4]", [3.0, 4.0])}]
    for k, keys in enumerate(jobs_):
        config = {}
        for key, (_, v) in keys.items():
            set_path(config, key, v)
        overrides = [f"{key}={text}" for key, (text, _) in keys.items()]
        write_job(root, str(k), overrides + ["experiment=published_code", "+extra=1e-3"],
                  make_summary(k, agents=1), config)
    rows = report.aggregate(root)
    for r, keys in zip(rows[::4], jobs_):
        for key, (_, v) in keys.items():
            assert r[key] == v and type(r[key]) is type(v), (key, r[key])
        assert r["experiment"] == "published_code"  # a group choice, which config.yaml does not hold
        assert r["extra"] == 1e-3 and type(r["extra"]) is float  # "1e-3": a float, as Hydra reads it
    report.write_report(root)
    _, csv_rows = read_csv(root / "sweep.csv")
    assert [tuple(c[k] for k in ("agent.eta", "steps", "plant.tag", "agent.goal_mean")) for c in csv_rows[::4]] == [
        ("1e-05", "30", "007", "[1.0, 2.5]"), ("1.0", "60", "verlet", "[3.0, 4.0]")]
    assert (root / "plots" / "mean_goal_nll__agent.goal_mean.png").is_file()  # lists: categories


def test_interpolations_in_config_yaml(tmp_path):
    root = tmp_path / "m"
    write_job(root, "0", ["plant.dt=0.25", "out=x", "alias=9"], make_summary(0, agents=1),
              {"plant": {"dt": "${hydra:runtime.choices.plant}"}, "out": "${plant.dt}", "alias": "${seed}",
               "seed": 3})
    row = report.aggregate(root)[0]
    # plant.dt and out (through plant.dt) need Hydra's resolver: the overrides' values, typed;
    # alias resolves within config.yaml.
    assert (row["plant.dt"], row["out"], row["alias"]) == (0.25, "x", 3)


def test_override_values_read_as_yaml():
    assert swept.override_value("1e-05") == 1e-05
    assert swept.override_value("1.0e-04") == 1e-04
    assert swept.override_value("-1") == -1 and type(swept.override_value("-1")) is int
    assert swept.override_value("[1, a]") == [1, "a"]
    assert swept.override_value("'7'") == "7"
    assert swept.override_value("true") is True and swept.override_value("null") is None
    assert swept.override_value("2024-01-01") == "2024-01-01"  # Hydra has no dates
    assert swept.override_value("[unclosed") == "[unclosed"  # not YAML: the string
    assert swept.text(1e-05) == "1e-05" and swept.text([1.0, "a"]) == '[1.0, "a"]' and swept.text(True) == "true"


@pytest.mark.slow
def test_main_prints_failed_job_and_summary(tmp_path, capsys):
    root = make_sweep(tmp_path / "multirun", integrators=("euler",))  # jobs 0-2 ok, 3-5 failed
    out = tmp_path / "report"
    assert report.main([str(root), "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    # Only the overrides that vary are shown (plant.integrator=euler is the same everywhere).
    assert lines[0] == "job 3 (plant.obs_noise_var=-1): no summary.json (failed or unfinished)"
    assert lines[-1] == f"6 jobs, 3 ok, 3 failed: wrote {out / 'sweep.csv'} and 9 plots"
    assert (out / "sweep.csv").is_file() and len(list((out / "plots").glob("*.png"))) == 9
    assert not (root / "sweep.csv").exists()


def test_quiet(tmp_path, capsys):
    root = tmp_path / "m"
    write_job(root, "0", ["a=1"], make_summary(0, agents=1))
    write_job(root, "1", ["a=2"])
    assert report.main([str(root), "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    assert (root / "sweep.csv").is_file()


def test_all_failed_returns_1(tmp_path, capsys):
    root = tmp_path / "m"
    write_job(root, "0", ["plant.obs_noise_var=-1"])
    write_job(root, "1", ["plant.obs_noise_var=-2"])
    assert report.main([str(root)]) == 1
    out = capsys.readouterr().out
    assert "job 1 (plant.obs_noise_var=-2): no summary.json" in out
    assert "2 jobs, 0 ok, 2 failed" in out
    with open(root / "sweep.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["job"], r["status"]) for r in rows] == [("0", "failed"), ("1", "failed")]
    assert not (root / "plots").exists()


def test_empty_dir_returns_1(tmp_path, capsys):
    (tmp_path / "empty" / "notajob").mkdir(parents=True)
    assert report.main([str(tmp_path / "empty")]) == 1
    assert "no jobs" in capsys.readouterr().err
    assert not (tmp_path / "empty" / "sweep.csv").exists()


def test_missing_dir_returns_2(tmp_path, capsys):
    assert report.main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err
    (tmp_path / "file").write_text("x")
    assert report.main([str(tmp_path / "file")]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_environment_mismatch_warning(tmp_path, capsys):
    root = tmp_path / "m"
    # The same overrides everywhere (as in repeated runs): no swept key varies, so no plots.
    write_job(root, "0", ["a=1"], make_summary(0), env=ENV)
    write_job(root, "1", ["a=1"], make_summary(1), env={**ENV, "jax": "0.4.31", "python": "3.12.0"})
    write_job(root, "2", ["a=1"], make_summary(2), env={**ENV, "jax": "0.4.31"})
    result = report.write_report(root)
    assert result["plots"] == []
    assert len(result["warnings"]) == 1  # python may differ; devices etc. agree
    (w,) = result["warnings"]
    assert "jax is 0.4.30 (job 0); 0.4.31 (jobs 1, 2)" in w
    assert report.main([str(root), "--quiet"]) == 0
    assert "jax is 0.4.30 (job 0); 0.4.31 (jobs 1, 2)" in capsys.readouterr().err


def test_nested_sweeps_sorted_numerically(tmp_path):
    root = tmp_path / "m"
    for name in ("a/10", "a/2", "a/1", "b/0"):
        write_job(root, name, [f"k={name[-1]}"], make_summary(0, agents=1, paired=False))
    (root / "multirun.yaml").write_text("{}\n")
    rows = report.aggregate(root)
    assert [r["job"] for r in rows][::4] == ["a/1", "a/2", "a/10", "b/0"]
    # Without pairs there are no paired columns, and no reference.
    assert not any(k.startswith("paired_") for k in rows[0]) and {r["reference"] for r in rows} == {None}


def test_categorical_and_log_axes():
    assert figures.use_log([1e-6, 1e-4, 1e-2])
    assert not figures.use_log([1.0, 10.0, 40.0])
    assert not figures.use_log([-1.0, 1e3])
    assert swept.is_number(1e-05) and swept.is_number(3)
    assert not swept.is_number("verlet") and not swept.is_number(False) and not swept.is_number(float("nan"))


def test_too_many_lines_keeps_most_common(tmp_path):
    root = tmp_path / "m"
    two = dict(list(CONDITIONS.items())[:2])
    job = 0
    for b in ("0", "1", "2", "3", "4"):  # 3 values of a x 5 values of b x 2 conditions = 30 lines
        for a in ("1", "2", "3"):
            write_job(root, str(job), [f"a={a}", f"b={b}"], make_summary(job, two, agents=1))
            job += 1
    write_job(root, str(job), ["a=1", "b=3"], make_summary(job, two, agents=1))  # b=3 is now most common
    ok = [j for j in jobs.load_jobs(root) if j.ok]
    plan = figures.plan(ok, "a", ["a", "b"], lines_per_combo=2)
    assert plan.note == "only jobs with b=3 (most common values)"
    assert plan.others == []
    assert sorted(j.swept["a"] for j in plan.jobs) == [1, 1, 2, 3]
    # Few enough lines: nothing is dropped, b splits the lines.
    few = figures.plan([j for j in ok if j.swept["b"] in (0, 1)], "a", ["a", "b"], 2)
    assert few.note is None and few.others == ["b"] and len(few.jobs) == 6
    result = report.write_report(root)
    assert (root / "plots" / "mean_surprise__a.png").is_file()
    assert (root / "plots" / "paired_final_error__b.png").is_file()
    assert len(result["plots"]) == 2 * (5 + 4)


def test_condition_colors_are_the_run_figures_colours():
    from carx_jax.plots import condition_colors

    a = figures.condition_colors(["coupled", "uncoupled", "zero"])
    assert a == figures.condition_colors(["coupled", "uncoupled", "coupled", "zero"])
    assert a == condition_colors(["coupled", "uncoupled", "zero"])  # a sweep's plots match its runs' figures
    assert len(set(a.values())) == 3


@pytest.mark.slow
def test_python_m_runs_the_command(tmp_path):
    root = tmp_path / "m"
    write_job(root, "0", ["a=1"], make_summary(0, agents=1))
    out = subprocess.run([sys.executable, "-m", "carx_jax.report", str(root)], capture_output=True, text=True,
                         timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("wrote " + str(root / "sweep.csv") + " and 0 plots")


def test_public_api():
    assert report.main is report.cli.main and report.write_report is report.cli.write_report
    assert report.aggregate is table.aggregate


def test_a_pair_without_the_reference_is_left_out_with_a_warning(tmp_path):
    root = tmp_path / "m"
    s = make_summary(0, agents=1)
    odd = dataclasses.replace(s.paired[1], first="uncoupled_efe")  # zero_u against uncoupled_efe
    write_job(root, "0", ["a=1"], dataclasses.replace(s, paired=(s.paired[0], odd, s.paired[2])))
    result = report.write_report(root)
    (w,) = result["warnings"]
    assert w == ("job 0: summary.json compares 'zero_u' with 'uncoupled_efe', not with the reference "
                 "'coupled_efe'; sweep.csv leaves that pair out")
    by_condition = {r["condition"]: r for r in report.aggregate(root)}
    assert by_condition["zero_u"]["paired_mean_goal_nll_diff"] is None
    assert by_condition["constant_u"]["paired_mean_goal_nll_diff"] == paired_value(0, 3, 0, "mean_goal_nll")
