"""Tests of carx_jax.tables.summary_markdown: a table per condition with the columns it has,
a paired table per pair, n/a for undefined numbers, and names with ``_`` and ``|`` that
cannot break a table."""

import re

import numpy as np
import pytest

from carx_jax.aggregate import summarize
from carx_jax.summary import Summary, Task
from carx_jax.tables import escape, summary_markdown
from fake_runs import OLD_PER_STEP, fake_condition

ALL = ("mean_surprise", "mean_goal_nll", "final_position", "final_error", "final_control", "control_effort")
NAMES = ("coupled", "un_coupled", "zero_input", "lqg|x_1")
TASK = Task(("mass 1", "mass 2"), ("force",), (0, None), (-1.0,), (1.0,), 0.05, (1.0, 1.0), (0.1, 0.1))


def cells(line):
    """The cells of a GFM table row (split at unescaped pipes)."""
    assert line.startswith("|") and line.endswith("|"), line
    return [c.strip() for c in re.split(r"(?<!\\)\|", line[1:-1])]


def tables(md):
    """{heading: [header cells, row cells...]} of every section's table."""
    out, heading, rows = {}, None, None
    for line in md.splitlines():
        if line.startswith("## "):
            heading, rows = line[3:], []
            out[heading] = rows
        elif line.startswith("|") and not line.startswith("|---"):
            rows.append(cells(line))
    return out


def four(rng):
    E = 40
    return {
        "coupled": fake_condition(rng, E=E, metrics=ALL, diverged=(1,)),
        "un_coupled": fake_condition(rng, E=E, metrics=ALL, shift=0.3),
        "zero_input": fake_condition(rng, E=E, metrics=ALL[1:], per_step_fields=OLD_PER_STEP[1:], shift=0.5),
        "lqg|x_1": fake_condition(rng, E=E, metrics=ALL, extra=("mean_pred_var",), settle=False),
    }


@pytest.fixture
def summary():
    return summarize(four(np.random.default_rng(61)), task=TASK,
                     controllers={"zero_input": "zero", "lqg|x_1": "lqg_gain"})


def test_four_conditions_render_as_tables(summary):
    md = summary_markdown(summary, title="four runs")
    assert md.startswith("# four runs\n") and md.endswith("\n")
    t = tables(md)
    assert list(t) == ["Condition: coupled", "Condition: un_coupled", "Condition: zero_input",
                       "Condition: lqg\\|x_1", "Paired: un_coupled - coupled", "Paired: zero_input - coupled",
                       "Paired: lqg\\|x_1 - coupled"]
    for heading, rows in t.items():
        assert len({len(r) for r in rows}) == 1, heading  # every row as wide as the header
    base = ["agent", "output", "mean goal NLL", "final position", "final error", "final control", "control effort"]
    settle = ["mean settle step", "settled share", "median settle step"]
    assert t["Condition: coupled"][0] == base[:2] + ["mean surprise"] + base[2:] + settle
    assert t["Condition: zero_input"][0] == base + settle  # no surprise column
    assert t["Condition: lqg\\|x_1"][0] == base[:2] + ["mean surprise"] + base[2:] + ["mean pred var"]  # no settling
    for name in ("coupled", "un_coupled", "zero_input", "lqg\\|x_1"):
        rows = t[f"Condition: {name}"]
        assert [r[:2] for r in rows[1:]] == [["0", "mass 1"], ["1", "mass 2"]]
        control = [rows[0].index("final control"), rows[0].index("control effort")]
        assert [rows[2][j] for j in control] == ["n/a", "n/a"]  # agent 1 is passive: no control metrics
        assert "n/a" not in [rows[1][j] for j in control]
    assert "Controller: zero; episodes: 40, diverged: 0" in md
    assert "Controller: lqg_gain; episodes: 40, diverged: 0" in md
    assert "Controller: arx_efe; episodes: 40, diverged: 1" in md
    m = summary.conditions["un_coupled"].agents[1].metrics["final_error"]
    un = t["Condition: un_coupled"]
    assert un[2][un[0].index("final error")] == f"{m.mean:.3g} [{m.ci95[0]:.3g}, {m.ci95[1]:.3g}]"
    s = summary.conditions["coupled"].agents[0].settled
    assert t["Condition: coupled"][1][-2] == f"{s.share:.3g} [{s.ci95[0]:.3g}, {s.ci95[1]:.3g}]"


def test_paired_tables(summary):
    t = tables(summary_markdown(summary))
    head = t["Paired: lqg\\|x_1 - coupled"][0]
    assert head == ["agent", "output", "metric", "mean diff (lqg\\|x_1 - coupled)", "share coupled better",
                    "sign-test p", "Wilcoxon p"]
    rows = t["Paired: lqg\\|x_1 - coupled"][1:]
    assert [r[2] for r in rows] == ["mean surprise", "mean goal NLL", "final error", "control effort",
                                    "mean surprise", "mean goal NLL", "final error"]  # agent 1: no control
    zero = [r[2] for r in t["Paired: zero_input - coupled"][1:]]
    assert "mean surprise" not in zero and len(zero) == 3 + 2
    stat = summary.pair("un_coupled").agents[0].metrics["mean_goal_nll"]
    row = t["Paired: un_coupled - coupled"][2]
    assert row[2] == "mean goal NLL"
    assert row[3] == f"{stat.diff.mean:.3g} [{stat.diff.ci95[0]:.3g}, {stat.diff.ci95[1]:.3g}]"
    assert row[5:] == [f"{stat.sign_test_p:.1e}", f"{stat.wilcoxon_p:.1e}"]


def test_undefined_numbers_are_n_a_and_json_renders_the_same(summary):
    rng = np.random.default_rng(62)
    dead = summarize({"dead": fake_condition(rng, E=4, diverged=range(4)), "alive": fake_condition(rng, E=4)})
    t = tables(summary_markdown(dead))
    row = t["Condition: dead"][1]
    assert row[:2] == ["0", "output 1"]  # summarize's default task names the outputs
    assert row[2:] == ["n/a"] * (len(row) - 2)  # no finite episode: every number undefined
    paired_row = t["Paired: alive - dead"][1]
    assert paired_row[3:] == ["n/a"] * 4
    assert summary_markdown(summary.to_json()) == summary_markdown(summary)
    one = summary_markdown(Summary({}, {"only": summary.conditions["coupled"]}))
    assert "Paired" not in one and list(tables(one)) == ["Condition: only"]
    assert tables(one)["Condition: only"][0][0:2] == ["agent", "mean surprise"]  # no task: no output column


@pytest.mark.parametrize("raw, escaped", [
    ("plain", "plain"), ("zero_input", "zero_input"), ("a|b", "a\\|b"), ("_x_", "\\_x\\_"),
    ("a*b`c", "a\\*b\\`c"), ("two\nlines", "two lines"), ("back\\slash", "back\\\\slash"),
])
def test_escape(raw, escaped):
    assert escape(raw) == escaped
