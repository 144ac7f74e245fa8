"""carx-jax-report: sweep.csv and plots from a (synthetic) Hydra multirun folder."""

import csv
import json

import pytest

from carx_jax import report

NOISES = ("1.0e-06", "1.0e-04", "1.0e-02")
INTEGRATORS = ("euler", "verlet")
ENV = {"carx_jax": "0.1.0", "jax": "0.4.30", "jaxlib": "0.4.30", "numpy": "2.0.0", "python": "3.11.9",
       "devices": ["cpu:0"], "x64": True, "git_commit": "abc123"}

STAT_COLUMNS = [
    "condition", "agent", "episodes", "diverged",
    "mean_surprise", "mean_surprise_lo", "mean_surprise_hi",
    "mean_goal_nll", "mean_goal_nll_lo", "mean_goal_nll_hi",
    "final_position", "final_position_lo", "final_position_hi",
    "final_error", "final_error_lo", "final_error_hi",
    "final_control", "final_control_lo", "final_control_hi",
    "settle_step", "settle_step_lo", "settle_step_hi",
    "settled_share", "settled_lo", "settled_hi", "settle_step_median",
]
for _m in ("mean_surprise", "mean_goal_nll", "final_error"):
    STAT_COLUMNS += [f"paired_{_m}_diff", f"paired_{_m}_diff_lo", f"paired_{_m}_diff_hi",
                     f"paired_{_m}_share_first_better", f"paired_{_m}_wilcoxon_p", f"paired_{_m}_sign_p"]


def mean_ci(mean, half=0.25, n=20):
    if mean is None:
        return {"mean": None, "se": None, "ci95": [None, None], "n": 0}
    return {"mean": mean, "se": half / 1.96, "ci95": [mean - half, mean + half], "n": n}


def make_summary(job, agents=2, paired=True, null_ci=None):
    """Statistics with values that encode (job, condition, agent): mean_surprise = 10 job + agent (+0.5)."""
    conditions = {}
    for c, offset in (("coupled", 0.0), ("uncoupled", 0.5)):
        rows = []
        for a in range(agents):
            base = 10.0 * job + a + offset
            row = {"agent": a}
            for k, name in enumerate(("mean_surprise", "mean_goal_nll", "final_position", "final_error",
                                      "final_control", "settle_step")):
                row[name] = mean_ci(base + 100 * k)
            if null_ci == (c, a):
                row["mean_goal_nll"] = {"mean": base + 100, "se": None, "ci95": [None, None], "n": 1}
            row["settled"] = {"share": 0.5 + 0.1 * a, "ci95": [0.25, 0.75], "n": 20}
            row["settle_step_median"] = 30.0 + a
            rows.append(row)
        conditions[c] = {"episodes": 20, "diverged": 1 if c == "uncoupled" else 0, "agents": rows,
                         "per_step": {"mean_surprise": [[1.0, 2.0]]}}
    out = {"config": {"plant": {"obs_noise_var": 1e-4}}, "conditions": conditions}
    if paired:
        pa = []
        for a in range(agents):
            entry = {"agent": a}
            for k, m in enumerate(("mean_surprise", "mean_goal_nll", "final_error")):
                entry[m] = {"diff": mean_ci(-0.5 - a - job - 100 * k, half=0.1), "share_first_better": 0.75,
                            "share_first_better_ci95": [0.5, 0.9], "sign_test_p": 0.01,
                            "wilcoxon_p": None if a == 1 else 0.02, "n": 20}
            pa.append(entry)
        out["paired"] = {"first": "coupled", "second": "uncoupled", "episodes": 20, "agents": pa}
    return out


def write_job(root, name, overrides, summary=None, env=None):
    d = root / name
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))
    if env is not None:
        (d / "run_info.json").write_text(json.dumps({"environment": env, "wall_s": 1.0}))
    return d


def make_sweep(root, integrators=INTEGRATORS):
    """3 noise levels x 2 integrators (jobs 0-5), and job 6, which failed."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "multirun.yaml").write_text("hydra: {}\n")
    job = 0
    for integ in integrators:
        for noise in NOISES:
            overrides = [f"plant.obs_noise_var={noise}", f"plant.integrator={integ}", "+sweep=noise",
                         "mc.chunk=100", "agent=arx_efe", "agent.memory_y=2", "hydra.verbose=true"]
            write_job(root, str(job), overrides, make_summary(job, null_ci=("coupled", 1) if job == 2 else None),
                      env=ENV)
            job += 1
    write_job(root, str(job), ["plant.obs_noise_var=-1", "plant.integrator=euler", "+sweep=noise"])
    return root


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = make_sweep(tmp_path_factory.mktemp("multirun"))
    result = report.write_report(root)
    with open(root / "sweep.csv", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = [dict(zip(header, r)) for r in reader]
    return root, result, header, rows


def cell(rows, job, condition, agent, column):
    (row,) = [r for r in rows if r["job"] == job and r["condition"] == condition and r["agent"] == agent]
    return row[column]


def test_csv_header(sweep):
    _, _, header, _ = sweep
    # Swept keys in order of appearance; +sweep, mc.* and hydra.* are left out; "agent=..."
    # (a config group) would clash with the agent column and is renamed.
    assert header == ["job", "status", "plant.obs_noise_var", "plant.integrator", "override:agent",
                      "agent.memory_y"] + STAT_COLUMNS


def test_row_count_and_order(sweep):
    _, result, _, rows = sweep
    assert len(rows) == 6 * 2 * 2 + 1
    assert (result["jobs"], result["ok"], result["failed"]) == (7, 6, 1)
    assert [r["job"] for r in rows[:4]] == ["0"] * 4
    assert [(r["condition"], r["agent"]) for r in rows[:4]] == [
        ("coupled", "0"), ("coupled", "1"), ("uncoupled", "0"), ("uncoupled", "1")]
    assert [r["job"] for r in rows][::4] == ["0", "1", "2", "3", "4", "5", "6"]


def test_cell_values(sweep):
    _, _, _, rows = sweep
    assert cell(rows, "4", "uncoupled", "1", "mean_surprise") == "41.5"
    assert cell(rows, "4", "uncoupled", "1", "mean_surprise_lo") == "41.25"
    assert cell(rows, "4", "uncoupled", "1", "final_error_hi") == "341.75"
    assert cell(rows, "4", "uncoupled", "1", "diverged") == "1"
    assert cell(rows, "4", "uncoupled", "1", "episodes") == "20"
    assert cell(rows, "4", "uncoupled", "1", "settled_share") == "0.6"
    assert cell(rows, "4", "uncoupled", "1", "settle_step_median") == "31.0"
    assert cell(rows, "4", "uncoupled", "1", "plant.obs_noise_var") == "1.0e-04"  # as written
    assert cell(rows, "4", "uncoupled", "1", "plant.integrator") == "verlet"
    assert cell(rows, "4", "uncoupled", "1", "override:agent") == "arx_efe"


def test_none_ci_is_empty(sweep):
    _, _, _, rows = sweep
    assert cell(rows, "2", "coupled", "1", "mean_goal_nll") == "121.0"
    assert cell(rows, "2", "coupled", "1", "mean_goal_nll_lo") == ""
    assert cell(rows, "2", "coupled", "1", "mean_goal_nll_hi") == ""
    assert cell(rows, "2", "uncoupled", "1", "mean_goal_nll_lo") == "121.25"


def test_paired_columns_on_both_condition_rows(sweep):
    _, _, _, rows = sweep
    for cond in ("coupled", "uncoupled"):
        assert cell(rows, "3", cond, "1", "paired_mean_surprise_diff") == "-4.5"
        assert cell(rows, "3", cond, "1", "paired_mean_surprise_diff_lo") == "-4.6"
        assert cell(rows, "3", cond, "1", "paired_final_error_diff") == "-204.5"
        assert cell(rows, "3", cond, "1", "paired_mean_goal_nll_share_first_better") == "0.75"
        assert cell(rows, "3", cond, "1", "paired_mean_surprise_sign_p") == "0.01"
        assert cell(rows, "3", cond, "1", "paired_mean_surprise_wilcoxon_p") == ""  # None
        assert cell(rows, "3", cond, "0", "paired_mean_surprise_wilcoxon_p") == "0.02"


def test_failed_job_row(sweep):
    _, result, header, rows = sweep
    (row,) = [r for r in rows if r["job"] == "6"]
    assert row["status"] == "failed"
    assert row["plant.obs_noise_var"] == "-1"
    assert row["plant.integrator"] == "euler"
    assert all(row[c] == "" for c in STAT_COLUMNS)
    assert {r["status"] for r in rows if r["job"] != "6"} == {"ok"}
    assert result["failures"] == [
        "job 6 (plant.obs_noise_var=-1, plant.integrator=euler): no summary.json (failed or unfinished)"]


def test_plots_for_keys_with_two_or_more_values(sweep):
    root, result, _, _ = sweep
    names = {f"{s}__{k}.png" for s in ("mean_surprise", "mean_goal_nll", "final_error", "settled_share",
                                       "paired_mean_surprise", "paired_mean_goal_nll", "paired_final_error")
             for k in ("plant.obs_noise_var", "plant.integrator")}
    # Constant keys (agent.memory_y, agent) get no plot.
    assert {p.name for p in (root / "plots").iterdir()} == names
    assert sorted(p.name for p in result["plots"]) == sorted(names)
    for p in result["plots"]:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert p.stat().st_size > 5000


def test_no_temporary_files_left(sweep):
    root, _, _, _ = sweep
    leftovers = [p.name for d in (root, root / "plots") for p in d.iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_same_environment_no_warning(sweep):
    _, result, _, _ = sweep
    assert result["warnings"] == []


def test_aggregate_returns_rows(sweep):
    root, _, header, _ = sweep
    rows = report.aggregate(root)
    assert len(rows) == 25
    assert list(rows[0]) == header
    r = [r for r in rows if r["job"] == "1" and r["condition"] == "coupled" and r["agent"] == 0][0]
    assert r["mean_surprise"] == 10.0
    assert r["mean_goal_nll_lo"] == 109.75
    assert rows[-1]["status"] == "failed" and rows[-1]["mean_surprise"] is None


def test_main_prints_failed_job_and_summary(tmp_path, capsys):
    root = make_sweep(tmp_path / "multirun", integrators=("euler",))  # jobs 0-2 ok, 3 failed
    out = tmp_path / "report"
    assert report.main([str(root), "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    # Only the overrides that vary are shown (plant.integrator=euler is the same everywhere).
    assert lines[0] == "job 3 (plant.obs_noise_var=-1): no summary.json (failed or unfinished)"
    assert lines[-1] == f"4 jobs, 3 ok, 1 failed: wrote {out / 'sweep.csv'} and 7 plots"
    assert (out / "sweep.csv").is_file() and len(list((out / "plots").glob("*.png"))) == 7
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
    assert [r["job"] for r in rows][::2] == ["a/1", "a/2", "a/10", "b/0"]
    # Without a "paired" block the paired cells are empty.
    assert all(r["paired_mean_surprise_diff"] is None for r in rows)


def test_categorical_and_log_axes():
    assert report._use_log([1e-6, 1e-4, 1e-2])
    assert not report._use_log([1.0, 10.0, 40.0])
    assert not report._use_log([-1.0, 1e3])
    assert report._as_float("1.0e-05") == 1e-05
    assert report._as_float("verlet") is None and report._as_float("false") is None


def test_too_many_lines_keeps_most_common(tmp_path):
    root = tmp_path / "m"
    job = 0
    for b in ("0", "1", "2", "3", "4"):  # 3 values of a x 5 values of b x 2 conditions = 30 lines
        for a in ("1", "2", "3"):
            write_job(root, str(job), [f"a={a}", f"b={b}"], make_summary(job, agents=1))
            job += 1
    write_job(root, str(job), ["a=1", "b=3"], make_summary(job, agents=1))  # b=3 is now most common
    jobs = report._load_jobs(root)
    plan = report._plan([j for j in jobs if j.ok], "a", ["a", "b"], lines_per_combo=2)
    assert plan.note == "only jobs with b=3 (most common values)"
    assert plan.others == []
    assert sorted(j.swept["a"] for j in plan.jobs) == ["1", "1", "2", "3"]
    # Few enough lines: nothing is dropped, b splits the lines.
    few = report._plan([j for j in jobs if j.ok and j.swept["b"] in ("0", "1")], "a", ["a", "b"], 2)
    assert few.note is None and few.others == ["b"] and len(few.jobs) == 6
    result = report.write_report(root)
    assert (root / "plots" / "mean_surprise__a.png").is_file()
    assert (root / "plots" / "paired_final_error__b.png").is_file()
    assert len(result["plots"]) == 14
