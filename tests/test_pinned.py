"""Numbers recorded before the redesign of the engine's contracts stay, to the bit.

``tests/data/summary_before_redesign*.json`` are the summary.json files that the engine of
version 0.2.0 (commit 1576c6b) wrote for
``carx-jax episodes=300 steps=40 mc.chunk_size=128 output.figures=false``, one per kind of
machine: XLA compiles for the CPU it runs on, and the closed loop's last bits differ between
CPU kinds (measured: an AMD EPYC with AVX2 and the machine of the first recording differ from
the 14th digit on, for 0.2.0 and today's engine alike). The same experiment must give the
numbers 0.2.0 gave on one of these machines: every mean, standard error, CI and count of every
metric and per-step curve, the settled shares, the medians and the paired mean differences,
bit for bit. The p-values and the Wilson intervals are now scipy.stats' (the same formulas,
computed in another order), so they are held to a few units in the last place instead.

On a kind of machine not recorded yet, ``test_this_machine_kind_is_recorded`` fails and says
how to record it (run commit 1576c6b's engine there, and add its summary.json here).

- ``summary_before_redesign.json``: the first recording (CPU not noted; the 2026-12 VMs
  before 2026-12-16).
- ``summary_before_redesign_amd_epyc.json``: an AMD EPYC VM, AVX2 without AVX-512 (2026-12-16).
"""

import json
import math
import pathlib

import pytest

from carx_jax import experiment, load_config, montecarlo

RECORDED = sorted((pathlib.Path(__file__).parent / "data").glob("summary_before_redesign*.json"))
ARGS = ["episodes=300", "steps=40", "mc.chunk_size=128", "output.figures=false"]
ULPS = 8  # Wilson bounds: scipy's arrangement of the same closed form (measured: within 4.5 ulp)
P_RTOL = 1e-11  # sign-test and Wilcoxon p: scipy's exact tail sums and normal tail (measured: 1.6e-12)


def _this_machines(recorded: list[dict], new: dict) -> dict | None:
    """The recording whose per-step curves this run reproduces exactly (the machine kind's), else None."""
    return next((old for old in recorded if all(
        new["conditions"][name]["per_step"] == cond["per_step"] for name, cond in old["conditions"].items())), None)


@pytest.fixture(scope="module")
def runs():
    cfg = load_config(ARGS)
    return [json.loads(p.read_text()) for p in RECORDED], experiment.summarize(cfg, montecarlo.run(cfg)).to_json()


@pytest.fixture(scope="module")
def pair(runs):
    recorded, new = runs
    return _this_machines(recorded, new) or recorded[0], new  # no match: the checks below show the differences


def test_this_machine_kind_is_recorded(runs):
    recorded, new = runs
    assert len(recorded) >= 2
    assert _this_machines(recorded, new) is not None, (
        "this run reproduces none of the recorded machines' numbers: on a new kind of CPU, run "
        "`git worktree add /tmp/v020 1576c6b` and its `carx-jax episodes=300 steps=40 mc.chunk_size=128 "
        "output.figures=false` here, and add its summary.json to tests/data/ as summary_before_redesign_<cpu>.json; "
        "on a recorded machine, the engine's numbers have changed")


def _close_ulps(a, b, ulps=ULPS):
    if a is None or b is None:
        return a is b
    return abs(a - b) <= ulps * math.ulp(max(abs(a), abs(b), 1e-300))


def _same_share(old, new):
    assert new["share"] == old["share"] and new["n"] == old["n"]
    assert all(_close_ulps(x, y) for x, y in zip(old["ci95"], new["ci95"])), (old, new)


#: Keys added to the config after the recording, with the values that keep the recorded behaviour
#: (``stats.reference`` names the reference condition: any value)
ADDED = {"plant": {"process_noise_var": 0.0, "actuated": []},
         "agent": {"coupling": "full", "memory_other_u": 0, "optimizer": "stationary", "horizon": 1,
                   "opt": {"steps": None, "restarts": 6, "method": "adam", "learning_rate": 0.05,
                           "constraint": "project", "barrier": [1e-2, 1e-10], "line_search": 10, "race": [0, 0]},
                   "nested": {"solver": "jacobi", "iters": 3, "restarts": None, "steps": None}},
         "stats": {"reference": None}}


def test_config_is_the_recorded_one(pair):
    old, new = pair
    for key in ("seed", "episodes", "steps", "dtype", "agent", "plant", "stats"):
        added = ADDED.get(key, {})
        got = {k: v for k, v in new["config"][key].items() if k not in added} \
            if isinstance(new["config"][key], dict) else new["config"][key]
        assert got == old["config"][key], key
        for k, v in added.items():
            if v is not None:
                assert new["config"][key][k] == v, (key, k)


def test_every_condition_statistic_is_bit_identical(pair):
    old, new = pair
    assert list(new["conditions"]) == list(old["conditions"])
    for name, cond in old["conditions"].items():
        now = new["conditions"][name]
        assert (now["episodes"], now["diverged"]) == (cond["episodes"], cond["diverged"])
        for a_old, a_new in zip(cond["agents"], now["agents"], strict=True):
            for metric, stat in a_old.items():
                if metric == "settled":
                    _same_share(stat, a_new[metric])
                else:
                    assert a_new[metric] == stat, (name, a_old["agent"], metric)
            assert set(a_new) - set(a_old) == {"control_effort"}  # the one metric added
        assert now["per_step"] == cond["per_step"], name


def test_paired_statistics_are_the_recorded_ones(pair):
    old, new = pair
    (now,) = new["paired"]
    was = old["paired"]
    assert (now["first"], now["second"], now["episodes"]) == (was["first"], was["second"], was["episodes"])
    for a_old, a_new in zip(was["agents"], now["agents"], strict=True):
        for metric, stat in a_old.items():
            if metric == "agent":
                continue
            got = a_new[metric]
            assert got["diff"] == stat["diff"] and got["n"] == stat["n"], metric
            assert got["share_first_better"] == stat["share_first_better"]
            assert all(_close_ulps(x, y) for x, y in zip(stat["share_first_better_ci95"],
                                                          got["share_first_better_ci95"]))
            for p in ("sign_test_p", "wilcoxon_p"):
                assert got[p] == pytest.approx(stat[p], rel=P_RTOL, abs=0.0), (metric, p)
