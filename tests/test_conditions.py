"""Conditions as presets: any number, any controller, the same noise, the reference paired against the rest."""

import dataclasses
import functools
import json

import numpy as np
import pytest

import carx_jax
from carx_jax import ConfigError, conditions, episode, experiment, load_config, montecarlo
from carx_jax.engine import groups as engine_groups
from carx_jax.plants import msd

STEPS = 20
FOUR = ["episodes=24", f"steps={STEPS}", "mc.chunk_size=16", "mc.keep_trajectories=24", "mc.progress=off",
        "output.figures=false"]


@pytest.fixture(scope="module")
def four():
    cfg = load_config([*FOUR, "conditions=[coupled,uncoupled,zero,constant]"])
    return cfg, montecarlo.run(cfg)


@pytest.fixture(scope="module")
def two():
    cfg = load_config(FOUR)
    return cfg, montecarlo.run(cfg)


def test_presets_resolve_to_controllers_and_settings():
    cfg = load_config(["conditions=[coupled,uncoupled,zero,constant]"])
    assert cfg.condition_names == ("coupled", "uncoupled", "zero", "constant")
    assert [c.controller for c in cfg.conditions] == ["arx_efe", "arx_efe", "zero", "constant"]
    assert cfg.settings("uncoupled") == dataclasses.replace(cfg.agent, coupled=False)
    assert cfg.settings("coupled").eta == cfg.agent.eta  # the agent section reaches every ARX-EFE condition
    assert load_config(["agent.eta=0.5"]).settings("uncoupled").eta == 0.5
    assert cfg.settings("constant").u == (0.0, 1.0)
    assert cfg.reference == "coupled" and load_config(["stats.reference=uncoupled"]).reference == "uncoupled"


def test_the_coupled_and_uncoupled_agents_share_one_program_and_the_others_get_their_own(four):
    cfg, _ = four
    groups = engine_groups.make_groups([cfg])
    assert [g.names for g in groups] == [("coupled", "uncoupled"), ("zero",), ("constant",)]
    # the feature mask is the only per-condition leaf of the ARX-EFE group
    (arx, *_) = groups
    stacked = [leaf.shape for leaf, s in zip(__import__("jax").tree.leaves(arx.params), arx.stacked) if s]
    assert stacked == [(2, 2, 6)]


def test_every_condition_sees_the_same_noise(four):
    cfg, res = four
    noise = np.asarray(episode.episode_noise(cfg.seed, np.arange(cfg.episodes), STEPS, 2))
    sd = np.sqrt(cfg.plant.obs_noise_var)
    for name, r in res.items():
        # the first reading is taken from the resting initial state: it is the noise alone
        np.testing.assert_array_equal(r.kept.y[:, 0], 0.0 + sd * noise[:, 0], err_msg=name)
    zero = res["zero"].kept
    np.testing.assert_array_equal(zero.u, 0.0)
    np.testing.assert_array_equal(zero.z, 0.0)  # never pushed: the plant stays at rest
    np.testing.assert_array_equal(zero.y, sd * noise[:, :STEPS])  # every reading is the episode's noise


def test_the_constant_control_drives_the_plant_as_the_plant_alone_would(four):
    cfg, res = four
    r = res["constant"].kept
    np.testing.assert_array_equal(r.u, np.broadcast_to([0.0, 1.0], r.u.shape))
    step = msd.discretize(msd.make_params(cfg.plant, np.float64), integrator="verlet", substeps=cfg.plant.substeps)
    state, u = np.zeros(4), np.array([0.0, 1.0])
    for k in range(STEPS):
        state = np.asarray(step.phi) @ state + np.asarray(step.gamma) @ u
        np.testing.assert_allclose(r.z[:, k], np.broadcast_to(state[:2], (cfg.episodes, 2)), rtol=1e-12, atol=1e-14)


def test_arx_conditions_give_the_same_bits_beside_other_conditions_and_in_any_order(four, two):
    _, res4 = four
    _, res2 = two
    cfg = load_config([*FOUR, "conditions=[zero,uncoupled,coupled]"])
    res3 = montecarlo.run(cfg)
    for name in ("coupled", "uncoupled"):
        for other in (res4, res3):
            for k, v in res2[name].summaries.items():
                np.testing.assert_array_equal(other[name].summaries[k], v, err_msg=f"{name} {k}")
            for f, d in res2[name].per_step.items():
                for k in ("s1", "s2", "n"):
                    np.testing.assert_array_equal(other[name].per_step[f][k], d[k])
            for f, v in res2[name].kept.items():
                np.testing.assert_array_equal(other[name].kept[f], v)


def test_planning_conditions_give_the_same_bits_beside_each_other_as_alone():
    """An uncoupled planning condition runs one best response per step (its agents separate, so that is
    the fixed point) and a coupled one agent.nested.iters: each has a program of its own, and its
    numbers do not depend on what runs beside it (the uncoupled agents once ran the coupled
    condition's three nested iterations when both were in one run, and their plans moved by 0.4)."""
    plan = ["agent.optimizer=newton", "agent.horizon=2", "episodes=8", "mc.chunk_size=8", "mc.keep_trajectories=8"]
    both = load_config([*FOUR, *plan, "conditions=[coupled,uncoupled]"])
    assert [g.names for g in engine_groups.make_groups([both])] == [("coupled",), ("uncoupled",)]
    res = montecarlo.run(both)
    for name in ("uncoupled", "coupled"):
        alone = montecarlo.run(load_config([*FOUR, *plan, f"conditions=[{name}]"]))[name]
        for k, v in alone.summaries.items():
            np.testing.assert_array_equal(res[name].summaries[k], v, err_msg=f"{name} {k}")
        for f, v in alone.kept.items():
            np.testing.assert_array_equal(res[name].kept[f], v, err_msg=f"{name} {f}")


def test_control_effort_is_the_mean_square_control(four):
    _, res = four
    for name, r in res.items():
        u = np.asarray(r.kept.u, np.float64)
        np.testing.assert_allclose(r.summaries["control_effort"], (u * u).mean(axis=1), rtol=1e-13, err_msg=name)
    np.testing.assert_array_equal(res["zero"].summaries["control_effort"], 0.0)
    np.testing.assert_array_equal(res["constant"].summaries["control_effort"], np.broadcast_to([0.0, 1.0], (24, 2)))


def test_summary_has_each_conditions_own_metrics_and_pairs_the_reference_with_every_other(four):
    cfg, res = four
    summary = experiment.summarize(cfg, res)
    data = json.loads(summary.dumps())
    assert data["condition_order"] == ["coupled", "uncoupled", "zero", "constant"]
    assert [(p["first"], p["second"]) for p in data["paired"]] == [
        ("coupled", "uncoupled"), ("coupled", "zero"), ("coupled", "constant")]
    assert data["conditions"]["zero"]["controller"] == "zero"
    for name, has_model in (("coupled", True), ("zero", False), ("constant", False)):
        row = data["conditions"][name]["agents"][0]
        assert ("mean_surprise" in row) is has_model, name  # absent, not null, not NaN
        assert ("surprise" in data["conditions"][name]["per_step"]) is has_model
        assert row["control_effort"]["n"] == 24
    by_second = {p["second"]: p for p in data["paired"]}
    assert "mean_surprise" in by_second["uncoupled"]["agents"][0]
    assert "mean_surprise" not in by_second["zero"]["agents"][0]
    assert by_second["zero"]["agents"][0]["mean_goal_nll"]["n"] == 24
    # the paired difference is the per-episode difference of the two conditions' metrics
    d = res["zero"].summaries["mean_goal_nll"][:, 1] - res["coupled"].summaries["mean_goal_nll"][:, 1]
    assert by_second["zero"]["agents"][1]["mean_goal_nll"]["diff"]["mean"] == pytest.approx(d.mean(), rel=1e-12)
    other = experiment.summarize(dataclasses.replace(cfg, stats=dataclasses.replace(cfg.stats, reference="zero")), res)
    assert [(p.first, p.second) for p in other.paired] == [("zero", "coupled"), ("zero", "uncoupled"),
                                                            ("zero", "constant")]


def test_a_condition_from_a_file_or_inline_needs_no_python(tmp_path):
    preset = tmp_path / "push_half.yaml"
    preset.write_text("controller: constant\nsettings:\n  u: [0.5]\n")
    cfg = load_config(["steps=5", f"conditions=[coupled,{preset}]"])
    assert cfg.condition_names == ("coupled", "push_half") and cfg.settings("push_half").u == (0.5,)
    inline = carx_jax.ExperimentConfig(conditions=("zero", {"name": "gentle", "controller": "constant",
                                                            "settings": {"u": [0.1, 0.2]}}))
    assert inline.condition("gentle").settings == {"u": [0.1, 0.2]}
    qcr = carx_jax.ExperimentConfig(conditions=({"name": "no_info", "controller": "arx_efe",
                                                 "settings": {"efe_terms": {"info_gain": False}}},))
    assert qcr.settings("no_info").efe_terms == carx_jax.EFETerms(info_gain=False)
    assert qcr.settings("no_info").eta == qcr.agent.eta  # nested settings merge over the agent section


@pytest.mark.parametrize("overrides,field,allowed", [
    (["conditions=[coupled,mixed]"], "conditions[1]", "cautious, cautious_uncoupled, constant, coupled, explore"),
    (["conditions=[zero,zero]"], "conditions", "must not repeat a condition"),
    (["conditions=[]"], "conditions", "must name at least one condition"),
    (["stats.reference=zero"], "stats.reference", "must be one of the conditions: coupled, uncoupled"),
    (["conditions=[constant]", "plant.mass=[1.0,1.0,1.0]", "plant.damping=[0.1,0.1,0.1]",
      "plant.stiffness=[1.0,1.0,1.0]", "plant.init_position=[0.0,0.0,0.0]", "plant.init_velocity=[0.0,0.0,0.0]",
      "agent.goal_mean=[1.0,2.0,3.0]", "agent.goal_var=[1.0,1.0,1.0]"],
     "condition constant.u", "must have one entry per plant input (3"),
    (["conditions=[{name:big,controller:constant,settings:{u:[0.0,2.0]}}]"], "condition big.u[1]",
     "must lie within the limits of force 2, [-1.0, 1.0]"),
    (["conditions=[{name:x,controller:pd}]"], "controller (condition x)", "must be one of arx_efe, zero, constant"),
    (["conditions=[{name:x,controller:arx_efe,settings:{eta:-1.0}}]"], "agent.eta (condition x)", "must be >= 0"),
    (["conditions=[{name:x,controller:arx_efe,settings:{colour:1}}]"], "agent.colour (condition x)", "unknown key"),
    (["conditions=[{name:x,control:zero}]"], "conditions[0].control", "unknown key; allowed keys in a condition"),
    (["conditions=[{name:x,preset:nope}]"], "conditions[0].preset", "(the presets in configs/condition/)"),
    (["conditions=[{name:x,preset:zero,controller:zero}]"], "conditions[0].controller",
     "must be left out when the condition starts from a preset"),
    (["conditions=[{name:x,preset:[zero]}]"], "conditions[0].preset", "must be a preset name or the path"),
])
def test_bad_conditions_fail_in_one_line_naming_what_is_allowed(overrides, field, allowed):
    with pytest.raises(ConfigError) as info:
        load_config(overrides)
    assert info.value.field == field, str(info.value)
    assert allowed in info.value.allowed, str(info.value)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", ["coupled", "zero", "constant"])
def test_a_declared_info_is_what_the_step_returns(name):
    """A factory that declares its info shapes (to spare the engine a trace) declares them right."""
    import jax

    from carx_jax import controllers

    cfg = load_config(["conditions=[coupled,zero,constant]"])
    ctrl = controllers.build(cfg.condition(name).controller, cfg.settings(name), cfg.context(name))
    y0 = jax.ShapeDtypeStruct((2,), np.float64)
    state = jax.eval_shape(ctrl.init, ctrl.params, y0)
    _, u, info = jax.eval_shape(ctrl.step, ctrl.params, state, y0, None)
    assert ctrl.info is not None and info._asdict() == ctrl.info
    assert u.shape == (2,)


def test_the_dual_control_family_are_the_same_agents_with_other_terms():
    cfg = load_config(["conditions=[coupled,qcr,qcr_uncoupled,cautious,cautious_uncoupled,explore,explore_uncoupled,"
                       "probing,probing_uncoupled]"])
    terms = {name: cfg.settings(name).efe_terms.names() for name in cfg.condition_names}
    assert terms == {
        "coupled": ("goal", "variance", "info_gain", "control_prior"),
        "qcr": ("goal", "control_prior"), "qcr_uncoupled": ("goal", "control_prior"),
        "cautious": ("goal", "variance", "control_prior"), "cautious_uncoupled": ("goal", "variance", "control_prior"),
        "explore": ("info_gain", "control_prior"), "explore_uncoupled": ("info_gain", "control_prior"),
        "probing": ("goal", "info_gain", "control_prior"), "probing_uncoupled": ("goal", "info_gain", "control_prior"),
    }
    assert [cfg.settings(n).coupled for n in cfg.condition_names] == [True, True, False, True, False, True, False,
                                                                      True, False]
    assert all(cfg.settings(n).eta == cfg.agent.eta for n in cfg.condition_names)  # the rest from the agent section


@pytest.mark.slow
def test_the_dual_control_family_runs_on_the_same_noise():
    cfg = load_config([*FOUR, "conditions=[coupled,qcr,cautious,explore]"])
    res = montecarlo.run(cfg)
    first = res["coupled"].kept.y[:, 0]
    for name, r in res.items():
        np.testing.assert_array_equal(r.kept.y[:, 0], first, err_msg=name)
        assert r.summaries["finite"].all() and "mean_surprise" in r.summaries
    # the EFE terms change the controls: the four conditions choose differently
    us = [res[n].kept.u for n in ("coupled", "qcr", "cautious", "explore")]
    assert all(not np.array_equal(us[0], u) for u in us[1:])


def test_a_preset_under_another_name_is_that_preset_with_its_settings_updated():
    """``{name, preset, settings}``: one table row keeps its name across plants whose presets differ."""
    cfg = load_config(["conditions=[coupled,{name:loose,preset:uncoupled,settings:{eta:0.5}},{preset:zero}]"])
    assert cfg.condition_names == ("coupled", "loose", "zero")
    loose = cfg.condition("loose")
    assert loose.controller == "arx_efe" and dict(loose.settings) == {"coupled": False, "eta": 0.5}
    assert cfg.settings("loose").coupled is False and cfg.settings("loose").eta == 0.5
    assert cfg.settings("loose").goal_var == cfg.settings("coupled").goal_var  # the rest from the agent section
    assert cfg.condition("zero").controller == "zero"


@pytest.mark.slow
def test_certainty_equivalence_and_caution_never_move_from_the_exact_zero_start():
    """qcr (goal and control prior) and cautious (plus the predictive variance) are the plant left alone, bit for bit.

    While every past control is 0 the posterior mean of the control coefficients is exactly 0 and
    their covariance with the other coefficients exactly 0 (the regressors' control entries are 0),
    so the goal term is the same for every u, the predictive variance grows with u^2, and the control
    prior picks u = 0 (the grid holds it exactly); the belief never changes in those coefficients and
    the agents never act (the turn-off of certainty equivalence and of caution). Only the information
    gain breaks the tie: the full EFE (coupled) moves.
    """
    cfg = load_config([*FOUR, "conditions=[qcr,qcr_uncoupled,cautious,cautious_uncoupled,zero,coupled]",
                       "mc.keep_trajectories=4"])
    res = montecarlo.run(cfg)
    for name in ("qcr", "qcr_uncoupled", "cautious", "cautious_uncoupled"):
        assert np.all(res[name].kept.u == 0.0), name
        np.testing.assert_array_equal(res[name].kept.y, res["zero"].kept.y, err_msg=name)
        np.testing.assert_array_equal(res[name].summaries["mean_goal_nll"], res["zero"].summaries["mean_goal_nll"])
    assert np.any(res["coupled"].kept.u != 0.0)


@functools.cache
def preset_families() -> dict[str, list[str]]:
    """The condition presets of configs/condition that run on the default plant, by controller (the
    planning ARX-EFE presets apart), the families with two or more members."""
    families: dict[str, list[str]] = {}
    for name in conditions.preset_names():
        try:
            cond = load_config([f"conditions=[{name}]"]).conditions[0]
        except ConfigError:  # a preset for another plant (pid_chain3: three masses)
            continue
        planning = cond.settings.get("optimizer") in ("newton", "optax")
        families.setdefault(cond.controller + (" planning" if planning else ""), []).append(name)
    return {k: v for k, v in families.items() if len(v) > 1}


FAMILIES = ("arx_efe", "arx_efe planning", "pid")  # preset_families()'s keys: a new family joins this list


def test_the_preset_families_hold_the_presets_that_share_a_controller():
    families = preset_families()
    assert set(families) == set(FAMILIES), "a new family of presets: add it to FAMILIES"
    assert {"coupled", "uncoupled", "qcr", "explore_uncoupled"} <= set(families["arx_efe"])
    assert {"planning", "team"} <= set(families["arx_efe planning"])


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES)
def test_every_preset_gives_the_same_bits_beside_the_others_of_its_controller(family):
    """Conditions of one controller share a program where their layouts agree; whatever decides the
    code must be in the layout, or a condition would run with its neighbour's setting. Each preset
    beside the others of its controller equals itself alone, every summary and kept array."""
    names = preset_families()[family]
    base = ["episodes=4", "steps=12", "mc.chunk_size=4", "mc.keep_trajectories=4", "mc.progress=off",
            "output.figures=false"]
    together = montecarlo.run(load_config([*base, f"conditions=[{','.join(names)}]"]))
    for name in names:
        alone = montecarlo.run(load_config([*base, f"conditions=[{name}]"]))[name]
        assert alone.controller == together[name].controller
        for k, v in alone.summaries.items():
            np.testing.assert_array_equal(together[name].summaries[k], v, err_msg=f"{name} {k}")
        for f, v in alone.kept.items():
            np.testing.assert_array_equal(together[name].kept[f], v, err_msg=f"{name} {f}")
