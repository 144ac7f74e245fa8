"""Tests of carx_jax.aggregate.summarize: summaries of any number of conditions, the
reference paired against every other, metrics a condition lacks left out, passive
agents without control metrics, and bit-for-bit agreement with the pre-redesign
two-condition summary (tests/reference_stats_v1.py).
"""

import json
import math

import numpy as np
import pytest

import reference_stats_v1 as old
from carx_jax import stats
from carx_jax.aggregate import PAIRED_FIELDS, SUMMARY_FIELDS, condition_summary, summarize
from carx_jax.summary import ConditionSummary, PairedSummary, Summary, Task
from fake_runs import OLD_METRICS, OLD_PER_STEP, fake_condition

EPS = np.finfo(np.float64).eps
# Tolerances where scipy replaced our code (see test_stats.py for the measured agreement):
WILSON_ATOL = 4.5 * EPS  # a few ulp of 1: both forms of center -+ delta round ~10 times
SIGN_RTOL = 1e-12  # the old lgamma-based tail: a few ulp of n log n (n <= 100 here) in log p
WILCOXON_RTOL = 1e-12  # the same z to a few roundings, amplified ~z^2 by erfc (z < 10 here)

ALL = ("mean_surprise", "mean_goal_nll", "final_position", "final_error", "final_control", "control_effort")


def bits(x):
    """A hashable bit-exact image of a JSON value (floats by hex: -0.0 != 0.0, no tolerance)."""
    if isinstance(x, dict):
        return tuple(sorted((k, bits(v)) for k, v in x.items()))
    if isinstance(x, (list, tuple)):
        return tuple(bits(v) for v in x)
    if type(x) is float:
        return ("float", x.hex())
    return (type(x).__name__, x)


def assert_plain_json(x):
    """Only str keys, and None/bool/int/finite float/str leaves (no numpy scalars, no NaN)."""
    if isinstance(x, dict):
        assert all(type(k) is str for k in x)
        for v in x.values():
            assert_plain_json(v)
    elif isinstance(x, list):
        for v in x:
            assert_plain_json(v)
    else:
        assert x is None or type(x) in (bool, int, float, str), type(x)
        assert type(x) is not float or math.isfinite(x)


# ----------------------------------------------------------------------------- the pre-redesign summary


@pytest.mark.parametrize("seed, agents", [(41, 2), (42, 1), (43, 3)])
def test_bit_identical_to_the_pre_redesign_summary(seed, agents):
    """Today's two conditions and metric set: every mean, CI of a mean, curve, settled share and
    settle median bit for bit; Wilson bounds and p-values to scipy's rounding."""
    rng = np.random.default_rng(seed)
    E = 90
    conditions = {"coupled": fake_condition(rng, E=E, A=agents, diverged=(0, 7, 50)),
                  "uncoupled": fake_condition(rng, E=E, A=agents, diverged=(7, 30, 31), shift=0.3)}
    ref = old.summarize(conditions)
    new = summarize(conditions).to_json()
    for name in conditions:
        r, n = ref["conditions"][name], new["conditions"][name]
        assert (n["episodes"], n["diverged"]) == (r["episodes"], r["diverged"])
        assert bits(n["per_step"]) == bits(r["per_step"])
        assert set(n["per_step"]) == set(OLD_PER_STEP)
        for ra, na in zip(r["agents"], n["agents"], strict=True):
            assert set(na) == set(ra)  # the same metrics, settled, settle median
            for metric in (*OLD_METRICS, "settle_step"):
                assert bits(na[metric]) == bits(ra[metric]), (name, metric)
            assert bits(na["settle_step_median"]) == bits(ra["settle_step_median"])
            assert bits(na["settled"]["share"]) == bits(ra["settled"]["share"])
            assert na["settled"]["n"] == ra["settled"]["n"]
            assert na["settled"]["ci95"] == pytest.approx(ra["settled"]["ci95"], rel=0.0, abs=WILSON_ATOL)
    (pair,) = new["paired"]
    rp = ref["paired"]
    assert (pair["first"], pair["second"], pair["episodes"]) == (rp["first"], rp["second"], rp["episodes"])
    for ra, na in zip(rp["agents"], pair["agents"], strict=True):
        assert set(na) == set(ra)
        for metric in old.PAIRED_FIELDS:
            r, n = ra[metric], na[metric]
            assert bits(n["diff"]) == bits(r["diff"])
            assert bits(n["share_first_better"]) == bits(r["share_first_better"]) and n["n"] == r["n"]
            assert n["share_first_better_ci95"] == pytest.approx(r["share_first_better_ci95"], rel=0.0,
                                                                 abs=WILSON_ATOL)
            assert n["sign_test_p"] == pytest.approx(r["sign_test_p"], rel=SIGN_RTOL, abs=0.0)
            assert n["wilcoxon_p"] == pytest.approx(r["wilcoxon_p"], rel=WILCOXON_RTOL, abs=0.0)


# ----------------------------------------------------------------------------- any conditions


def four_conditions(rng, E=50):
    return {
        "coupled": fake_condition(rng, E=E, metrics=ALL, diverged=(2,)),
        "uncoupled": fake_condition(rng, E=E, metrics=ALL, shift=0.3),
        "zero_input": fake_condition(rng, E=E, metrics=ALL[1:], per_step_fields=OLD_PER_STEP[1:], shift=0.6,
                                     diverged=(3, 4)),
        "lqg|x_1": fake_condition(rng, E=E, metrics=ALL, extra=("mean_pred_var",), settle=False),
    }


def test_any_number_of_conditions_and_json():
    rng = np.random.default_rng(51)
    conds = four_conditions(rng)
    s = summarize(conds, controllers={"zero_input": "zero", "lqg|x_1": "lqg"}, config={"episodes": 50})
    assert isinstance(s, Summary) and s.names == tuple(conds) and s.reference == "coupled"
    assert s.config == {"episodes": 50} and s.task == Task.default(2)
    assert [c.controller for c in s.conditions.values()] == ["arx_efe", "arx_efe", "zero", "lqg"]
    assert [(p.first, p.second) for p in s.paired] == [("coupled", n) for n in list(conds)[1:]]
    assert s.conditions["zero_input"].diverged == 2
    for name, cond in s.conditions.items():
        summaries = conds[name][0]
        assert set(cond.per_step) == set(conds[name][1])
        for a in cond.agents:
            expected = [m for m in SUMMARY_FIELDS if m in summaries] + (["mean_pred_var"] if "lqg" in name else [])
            assert list(a.metrics) == expected, name
            assert (a.settled is None) == ("settle_step" not in summaries)
    zero_pair = s.pair("zero_input")
    for a in zero_pair.agents:
        assert list(a.metrics) == [m for m in PAIRED_FIELDS if m != "mean_surprise"]
        ok = conds["coupled"][0]["finite"] & conds["zero_input"][0]["finite"]
        assert zero_pair.episodes == int(ok.sum()) == 47
        x, y = (conds[c][0]["control_effort"][ok, a.agent] for c in ("coupled", "zero_input"))
        assert a.metrics["control_effort"].to_json() == {**stats.paired(x, y)}
    assert list(s.pair("lqg|x_1").agents[0].metrics) == list(PAIRED_FIELDS)
    data = s.to_json()
    assert_plain_json(data)
    text = json.dumps(data, allow_nan=False, sort_keys=True)
    assert Summary.from_json(json.loads(text)) == s


def test_metric_order_is_preferred_then_as_given():
    rng = np.random.default_rng(52)
    summ, ps = fake_condition(rng, metrics=ALL, extra=("zeta", "alpha"))
    shuffled = {k: summ[k] for k in ("zeta", "control_effort", "finite", "final_error", "alpha", "settle_step",
                                     "mean_goal_nll", "mean_surprise", "final_control", "final_position")}
    cond = condition_summary(shuffled, ps)
    assert list(cond.agents[0].metrics) == [*SUMMARY_FIELDS, "zeta", "alpha"]


def test_reference_picks_the_pairs():
    rng = np.random.default_rng(53)
    conds = four_conditions(rng)
    s = summarize(conds, reference="zero_input")
    assert s.reference == "zero_input"
    assert [(p.first, p.second) for p in s.paired] == [("zero_input", n) for n in ("coupled", "uncoupled", "lqg|x_1")]
    one = summarize({"only": conds["coupled"]})
    assert one.reference == "only" and one.paired == ()


def test_passive_agent_has_no_control_metrics():
    rng = np.random.default_rng(54)
    conds = {"a": fake_condition(rng, metrics=ALL), "b": fake_condition(rng, metrics=ALL, shift=0.2)}
    task = Task(("mass 1", "mass 2"), ("force",), (0, None), (-1.0,), (1.0,), 0.05, (1.0, 1.0), (0.1, 0.1))
    s = summarize(conds, task=task)
    assert s.task is task
    for cond in s.conditions.values():
        active, passive = cond.agents
        assert "final_control" in active.metrics and "control_effort" in active.metrics
        assert "final_control" not in passive.metrics and "control_effort" not in passive.metrics
        assert "mean_goal_nll" in passive.metrics and passive.settled is not None
    active, passive = s.paired[0].agents
    assert "control_effort" in active.metrics and "control_effort" not in passive.metrics
    assert "final_control" not in s.to_json()["conditions"]["a"]["agents"][1]


def test_diverged_episodes_are_counted_and_excluded():
    rng = np.random.default_rng(55)
    summ, ps = fake_condition(rng, E=60, diverged=(3, 10, 59), metrics=ALL)
    cond = summarize({"c": (summ, ps)}).conditions["c"]
    assert (cond.episodes, cond.diverged) == (60, 3)
    ok = summ["finite"]
    for i, a in enumerate(cond.agents):
        for name in ALL:
            assert a.metrics[name].n == 57
            assert a.metrics[name].mean == pytest.approx(summ[name][ok, i].mean(), rel=1e-13)
        steps = summ["settle_step"][ok, i]
        settled = steps[steps >= 1]
        assert a.settled.to_json() == stats.proportion_ci(int(settled.size), 57)
        assert a.metrics["settle_step"].n == settled.size
        assert a.settle_step_median == (float(np.median(settled)) if settled.size else None)
    assert np.all(np.isfinite(cond.per_step["position"].mean)) and cond.per_step["position"].mean.shape == (12, 2)


def test_never_settled_and_all_diverged():
    rng = np.random.default_rng(56)
    summ, ps = fake_condition(rng, E=20)
    summ["settle_step"][:] = -1
    for a in condition_summary(summ, ps).agents:
        assert a.settled.share == 0.0 and a.settled.ci95[0] == 0.0
        assert a.metrics["settle_step"].to_json() == {"mean": None, "se": None, "ci95": [None, None], "n": 0}
        assert a.settle_step_median is None
    summ, ps = fake_condition(rng, E=5, diverged=range(5))
    s = summarize({"a": (summ, ps), "b": fake_condition(rng, E=5)})
    cond = s.conditions["a"]
    assert cond.diverged == 5
    for a in cond.agents:
        assert a.metrics["mean_surprise"].mean is None and a.settled.share is None
    assert np.all(np.isnan(cond.per_step["surprise"].mean))
    assert s.paired[0].episodes == 0
    assert s.paired[0].agents[0].metrics["final_error"].sign_test_p is None
    json.dumps(s.to_json(), allow_nan=False)


def test_bad_input_names_what_is_allowed():
    rng = np.random.default_rng(57)
    conds = {"coupled": fake_condition(rng), "uncoupled": fake_condition(rng)}
    with pytest.raises(ValueError, match=r"reference 'nope'.*'coupled', 'uncoupled'"):
        summarize(conds, reference="nope")
    with pytest.raises(ValueError, match=r"controllers names 'zero'.*allowed: 'coupled', 'uncoupled'"):
        summarize(conds, controllers={"zero": "zero"})
    with pytest.raises(ValueError, match="non-empty"):
        summarize({})
    with pytest.raises(ValueError, match="cannot pair 'coupled' \\(60 episodes\\) with 'short' \\(59"):
        summarize({"coupled": conds["coupled"], "short": fake_condition(rng, E=59)})
    with pytest.raises(ValueError, match="number of agents"):
        summarize({"coupled": conds["coupled"], "three": fake_condition(rng, A=3)})
    with pytest.raises(ValueError, match="task has 3 outputs"):
        summarize(conds, task=Task.default(3))
    summ, ps = fake_condition(rng)
    with pytest.raises(ValueError, match=r"'bad'.*summaries\['final_error'\] must have shape \(episodes=60"):
        summarize({"bad": ({**summ, "final_error": summ["final_error"][:-1]}, ps)})
    with pytest.raises(ValueError, match="no 'finite'"):
        summarize({"bad": ({k: v for k, v in summ.items() if k != "finite"}, ps)})
    with pytest.raises(ValueError, match=r"per_step\['goal_nll'\] lacks 'n'"):
        summarize({"bad": (summ, {"goal_nll": {"s1": np.zeros((3, 2)), "s2": np.zeros((3, 2))}})})


def test_typed_parts():
    rng = np.random.default_rng(58)
    s = summarize({"x": fake_condition(rng, E=30), "y": fake_condition(rng, E=30)})
    assert isinstance(s.conditions["x"], ConditionSummary) and isinstance(s.paired[0], PairedSummary)
    a = s.conditions["x"].agents[0]
    assert type(a.metrics["mean_goal_nll"].mean) is float and type(a.metrics["mean_goal_nll"].n) is int
    assert type(a.settled.ci95) is tuple and type(s.paired[0].agents[0].metrics["final_error"].sign_test_p) is float
