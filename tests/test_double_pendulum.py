"""Double pendulum (acrobot, pendubot): against DOP853 and an independent NumPy RK4 (tests/pendulum_oracle.py),
RK4's fourth order, energy (conserved to O(dt^4) without friction, never gained with it), the motor mask,
clipping, process noise, the Monte Carlo run's reproducibility, the presets, and one test per config check."""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pendulum_oracle as po
import pytest

import carx_jax
from carx_jax import ConfigError, load_config
from carx_jax import montecarlo as mc
from carx_jax.compose import compose_config
from carx_jax.plants import double_pendulum as dp

ORACLE_ATOL = 1e-5  # engine vs DOP853 (rtol = atol = 1e-12): angles over 10 s at dt = 0.01 (RK4's error ~1e-6)
RK4_ATOL = 1e-12  # engine vs the NumPy RK4: the same scheme, round-off only
ROUNDOFF = 1e-12  # energy may rise by this much per agent step with friction (round-off, not physics)
ORDER_RATIO = (14.0, 18.0)  # error ratio when dt halves: 2^4 = 16 for a fourth-order method (measured 14.4 to 15.7)
ENERGY_RATIO = (ORDER_RATIO[0], 36.0)  # energy drift when dt halves: at least 16 (fourth order), measured ~30
STEP = 0.1  # seconds per agent step of the default plant
S0 = (0.5, -0.3, 0.0, 0.0)

_k = np.arange(100)
TORQUES = {  # 100 agent steps (10 s) each; held over each agent step
    "free": np.zeros((100, 2)),
    "constant": np.tile([3.0, -1.0], (100, 1)),
    "piecewise": np.random.default_rng(7).uniform(-1.0, 1.0, (100, 2)),
    "sinusoid": np.stack([3.0 * np.sin(0.3 * _k), 1.5 * np.cos(0.2 * _k)], axis=1),
}


def config(**kw):
    return dp.DoublePendulumConfig(**kw)


def constants(cfg):
    return dp.prepare(jax.tree.map(jnp.asarray, dp.make_params(cfg, np.float64)))


def rods(cfg):
    return po.rods(cfg.mass, cfg.length, cfg.friction, cfg.gravity)


_RUNS = {}


def engine_run(cfg, s0, torques, w=None):
    """The engine's state after each agent step (the plant's own step function, jitted once per static
    configuration: the constants are arguments, so the cases of a test share one compiled program)."""
    plant = dp.build(cfg, np.float64)
    if plant.static not in _RUNS:
        def body(k, s, uw):
            s = plant.step(k, s, uw[0], uw[1])
            return s, s

        _RUNS[plant.static] = jax.jit(lambda k, s, u, w: jax.lax.scan(lambda c, x: body(k, c, x), s, (u, w))[1])
    k = plant.prepare(jax.tree.map(jnp.asarray, plant.params))
    ws = np.zeros_like(torques) if w is None else w
    return np.asarray(_RUNS[plant.static](k, jnp.asarray(s0, jnp.float64), jnp.asarray(torques), jnp.asarray(ws)))


# --------------------------------------------------------------------------- sin and cos


@pytest.mark.parametrize("scale", [1.0, 10.0, 1e3, 8e5])
def test_sincos_is_within_two_ulp_of_numpy(scale, rng):
    x = rng.uniform(-scale, scale, 200_000)
    s, c = jax.jit(dp.sincos)(jnp.asarray(x))
    for got, want in ((np.asarray(s), np.sin(x)), (np.asarray(c), np.cos(x))):
        assert np.all(np.abs(got - want) <= 2 * np.spacing(np.abs(want)) + 1e-300), scale
    special = np.array([0.0, np.pi / 4, np.pi / 2, np.pi, -np.pi, 1.5 * np.pi, 1e-300, -1e-8])
    s, c = jax.jit(dp.sincos)(jnp.asarray(special))
    np.testing.assert_allclose(np.asarray(s), np.sin(special), rtol=0, atol=1e-16)
    np.testing.assert_allclose(np.asarray(c), np.cos(special), rtol=0, atol=1e-16)


# --------------------------------------------------------------------------- against the oracles


@pytest.mark.parametrize("case", list(TORQUES))
def test_angles_match_dop853_over_ten_seconds(case):
    cfg, torques = config(), TORQUES[case]
    ref = po.solve(rods(cfg), S0, torques, STEP)
    got = engine_run(cfg, S0, torques)
    err = np.abs(got[:, :2] - ref[:, :2]).max()
    assert err < ORACLE_ATOL, err
    assert np.abs(ref[:, :2]).max() > 0.3  # it really swung


@pytest.mark.parametrize("case", list(TORQUES))
def test_step_matches_numpy_rk4(case):
    cfg, torques = config(), TORQUES[case]
    ref = po.rk4(rods(cfg), S0, torques, cfg.dt, cfg.substeps)
    np.testing.assert_allclose(engine_run(cfg, S0, torques), ref, rtol=0, atol=RK4_ATOL)


def test_step_matches_numpy_rk4_from_random_states_with_clipping_and_masks(rng):
    for actuated in ((True, True), (False, True), (True, False)):
        cfg = config(mass=(0.7, 1.3), length=(1.2, 0.8), friction=(0.05, 0.2), gravity=9.5, u_min=(-4.0, -2.0),
                     u_max=(5.0, 3.0), actuated=actuated)
        k, p = constants(cfg), rods(cfg)
        step = jax.jit(lambda s, u, k=k, a=actuated: dp.step(k, s, u, substeps=10, actuated=a))
        for _ in range(5):
            s = rng.uniform(-2.0, 2.0, 4)
            u = rng.uniform(-8.0, 8.0, 2)
            want = po.rk4(p, s, [po.applied(u, (-4.0, -2.0), (5.0, 3.0), actuated)], cfg.dt, cfg.substeps)[0]
            np.testing.assert_allclose(np.asarray(step(jnp.asarray(s), jnp.asarray(u))), want, rtol=0, atol=RK4_ATOL)


def test_jit_and_no_jit_agree():
    k = constants(config())
    s, u = jnp.asarray([0.4, -1.1, 0.3, 2.0]), jnp.asarray([2.0, -1.0])
    a = jax.jit(lambda s, u: dp.step(k, s, u, substeps=1))(s, u)
    with jax.disable_jit():
        b = dp.step(k, s, u, substeps=1)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-14)


def test_float32_follows_float64():
    """In float32 the plant uses XLA's own sin and cos (vectorised there) and keeps its dtype."""
    cfg = config()
    p32 = dp.make_params(cfg, np.float32)
    k32 = dp.prepare(jax.tree.map(jnp.asarray, p32))
    s = jnp.asarray(S0, jnp.float32)
    got = jax.jit(lambda s: dp.step(k32, s, jnp.asarray([3.0, -1.0], jnp.float32), substeps=10))(s)
    assert got.dtype == jnp.float32
    want = po.rk4(rods(cfg), S0, [[3.0, -1.0]], cfg.dt, cfg.substeps)[0]
    np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=0, atol=1e-5)


def test_rk4_converges_at_fourth_order():
    """One second of a large free swing (and a torque) against DOP853, with 20, 40, 80, 160 substeps
    (at 10 the ratio is still 12.8: dt = 0.1 s is not yet asymptotic for this swing)."""
    cfg = config(friction=(0.1, 0.2))
    s0, u = (1.0, -0.5, 0.0, 1.0), np.array([2.0, -1.0])
    ref = po.solve(rods(cfg), s0, [u], 1.0)[0]
    errs = []
    for n in (20, 40, 80, 160):
        k = constants(dataclasses.replace(cfg, dt=1.0 / n))
        got = jax.jit(lambda s: dp.step(k, s, jnp.asarray(u), substeps=n))(jnp.asarray(s0))
        errs.append(np.abs(np.asarray(got) - ref).max())
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > ORDER_RATIO[0]) & (ratios < ORDER_RATIO[1])), (errs, ratios)


# --------------------------------------------------------------------------- energy


def energies(cfg, s0, steps):
    states = engine_run(cfg, s0, np.zeros((steps, 2)))
    k = constants(cfg)
    return np.asarray(dp.energy(k, jnp.asarray(np.vstack([s0, states]))))


def test_energy_is_the_oracles():
    cfg = config(mass=(0.7, 1.3), length=(1.2, 0.8))
    s = np.array([0.4, -1.1, 0.3, 2.0])
    assert abs(float(dp.energy(constants(cfg), jnp.asarray(s))) - po.energy(rods(cfg), s)) < 1e-14


def test_without_friction_energy_drifts_by_order_dt4_only():
    """10 s of a free swing at dt = 0.02 and 0.01 (5 and 10 substeps of the 0.1 s agent step).

    The drift is at least fourth order; measured, it is fifth (ratio 30.2 to 32.6 on four swings), as for
    the harmonic oscillator, where RK4's growth factor R(iy) has |R(iy)|^2 = 1 - y^6/72 + y^8/576: one
    order better than the error in the state (the energy error of one step is O(dt^6), not O(dt^5))."""
    drift = {}
    for dt, n in ((0.02, 5), (0.01, 10)):
        e = energies(config(friction=(0.0, 0.0), dt=dt, substeps=n), S0, 100)
        drift[dt] = np.abs(e - e[0]).max()
    ratio = drift[0.02] / drift[0.01]
    assert drift[0.01] < 1e-5 and ENERGY_RATIO[0] < ratio < ENERGY_RATIO[1], (drift, ratio)


def test_with_friction_energy_never_increases():
    e = energies(config(friction=(0.1, 0.1)), (2.5, -1.0, 0.0, 3.0), 600)  # 60 s from a violent start
    assert np.diff(e).max() <= ROUNDOFF, np.diff(e).max()
    assert e[-1] < e[0] - 10.0  # and it did lose energy


# --------------------------------------------------------------------------- motors, limits, noise


@pytest.mark.parametrize("variant,passive", [(dp.AcrobotConfig, 0), (dp.PendubotConfig, 1)])
def test_an_input_without_a_motor_has_no_effect_bit_for_bit(variant, passive):
    cfg = variant(process_noise_var=0.25)
    plant = dp.build(cfg, np.float64)
    k = plant.prepare(jax.tree.map(jnp.asarray, plant.params))
    step = jax.jit(plant.step)
    s = jnp.asarray([0.3, -0.2, 0.5, 1.0])
    u, w = np.array([1.5, -2.5]), np.array([0.7, -1.3])
    ref = np.asarray(step(k, s, jnp.asarray(np.where(np.arange(2) == passive, 0.0, u)),
                          jnp.asarray(np.where(np.arange(2) == passive, 0.0, w))))
    for bad in (5.0, -1e6, np.nan, np.inf):
        u2, w2 = u.copy(), w.copy()
        u2[passive], w2[passive] = bad, 3.0
        np.testing.assert_array_equal(np.asarray(step(k, s, jnp.asarray(u2), jnp.asarray(w2))), ref)
    other = u.copy()
    other[1 - passive] += 1.0
    assert not np.array_equal(np.asarray(step(k, s, jnp.asarray(other), jnp.asarray(w))), ref)  # the motor acts


def test_a_torque_beyond_the_limits_acts_as_the_limit():
    cfg = config(u_min=(-4.0, -2.0), u_max=(5.0, 3.0))
    k = constants(cfg)
    step = jax.jit(lambda s, u: dp.step(k, s, u, substeps=10))
    s = jnp.asarray([0.3, -0.2, 0.5, 1.0])
    np.testing.assert_array_equal(np.asarray(step(s, jnp.asarray([9.0, -7.0]))),
                                  np.asarray(step(s, jnp.asarray([5.0, -2.0]))))
    np.testing.assert_array_equal(np.asarray(step(s, jnp.asarray([-9.0, 7.0]))),
                                  np.asarray(step(s, jnp.asarray([-4.0, 3.0]))))
    scalar = config(u_min=-1.0, u_max=2.0)
    assert scalar.signals().u_min == (-1.0, -1.0) and scalar.signals().u_max == (2.0, 2.0)


def test_process_noise_is_a_torque_added_after_clipping():
    cfg = config(process_noise_var=0.09)
    plant = dp.build(cfg, np.float64)
    assert plant.signals.disturbances == 2 and config().signals().disturbances == 0
    w = np.random.default_rng(3).standard_normal((20, 2))
    u = np.tile([20.0, -1.0], (20, 1))  # u1 clipped to 15, then the noise
    want = po.rk4(rods(cfg), S0, np.clip(u, -15.0, 15.0) + 0.3 * w, cfg.dt, cfg.substeps)
    np.testing.assert_allclose(engine_run(cfg, S0, u, w), want, rtol=0, atol=RK4_ATOL)


def test_observe_gives_the_unwrapped_angles_plus_noise():
    plant = dp.build(config(obs_noise_var=0.04), np.float64)
    p = jax.tree.map(jnp.asarray, plant.params)
    s = jnp.asarray([7.0, -13.0, 0.1, 0.2])
    np.testing.assert_array_equal(np.asarray(plant.observe(p, s, jnp.zeros(2))), [7.0, -13.0])
    np.testing.assert_allclose(np.asarray(plant.observe(p, s, jnp.asarray([1.0, -2.0]))), [7.2, -13.4], atol=1e-15)
    np.testing.assert_array_equal(np.asarray(plant.init(p)), np.zeros(4))  # hanging at rest


def test_signals_of_the_three_variants():
    for cfg, drives in ((dp.DoublePendulumConfig(), (0, 1)), (dp.AcrobotConfig(), (None, 1)),
                        (dp.PendubotConfig(), (0, None))):
        sig = cfg.signals()
        assert sig.drives == drives and sig.n_inputs == 2 and sig.n_outputs == 2
        assert sig.step_seconds == pytest.approx(0.1)
    assert {"double_pendulum", "acrobot", "pendubot"} <= set(carx_jax.plants.names())


def test_default_limits_hold_the_offset_pose_with_margin():
    """The static torques at theta = (0.5, 0.5): u2 = mu2 sin(theta2), u1 = u2 + mu1 sin(theta1)."""
    cfg = config()
    p = rods(cfg)
    u2 = p.mu2 * np.sin(0.5)
    u1 = u2 + p.mu1 * np.sin(0.5)
    np.testing.assert_allclose([u1, u2], [9.406, 2.352], atol=1e-3)
    assert max(u1, u2) * 1.5 < cfg.u_max and -cfg.u_max == cfg.u_min
    states = engine_run(config(obs_noise_var=0.0), (0.5, 0.5, 0.0, 0.0), np.tile([u1, u2], (50, 1)))
    np.testing.assert_allclose(states[-1], [0.5, 0.5, 0.0, 0.0], atol=1e-12)  # an equilibrium



def test_the_acrobot_rests_only_where_the_centre_of_mass_hangs_below_the_pivot():
    """docs/plants.md: with no shoulder torque the statics are mu1 sin(theta1) + mu2 sin(theta2) = 0.
    The pose (-0.10124, asin(3 sin 0.10124)) is held by u2 = mu2 sin(theta2); at (0.5, 0.5) no elbow
    torque holds it (link 1 falls back), and with default rods mu1 = 3 mu2."""
    cfg = dp.AcrobotConfig(obs_noise_var=0.0)
    p = rods(cfg)
    assert p.mu1 == pytest.approx(3.0 * p.mu2, rel=1e-15)
    th1 = -0.10124
    th2 = float(np.arcsin(-p.mu1 / p.mu2 * np.sin(th1)))
    u2 = p.mu2 * np.sin(th2)
    states = engine_run(cfg, (th1, th2, 0.0, 0.0), np.tile([0.0, u2], (50, 1)))
    np.testing.assert_allclose(states[-1], [th1, th2, 0.0, 0.0], atol=1e-12)  # an equilibrium
    for u2 in np.linspace(cfg.u_min, cfg.u_max, 13):  # (0.5, 0.5): link 1 leaves its angle whatever u2
        states = engine_run(cfg, (0.5, 0.5, 0.0, 0.0), np.tile([0.0, u2], (10, 1)))
        assert np.max(np.abs(states[:, :2] - 0.5)) > 0.05

# --------------------------------------------------------------------------- presets and runs


GOAL = ["agent.goal_mean=[0.5,0.5]", "agent.goal_var=[1.0,1.0]"]
SMALL = ["episodes=64", "steps=30", "agent.n_grid=101", "mc.keep_trajectories=64", "mc.progress=off",
         "mc.compile_cache=off", "output.figures=false"]


def test_presets_compose():
    plant = compose_config(["plant=acrobot", *GOAL]).plant
    assert plant.name == "acrobot" and list(plant.actuated) == [False, True]
    cfg = load_config(["plant=acrobot", *GOAL, "conditions=[zero,constant]"])
    assert isinstance(cfg.plant, dp.AcrobotConfig) and cfg.plant.actuated == (False, True)
    cfg = load_config(["plant=pendubot", *GOAL, "conditions=[zero]", "plant.u_max=[10.0,4.0]"])
    assert cfg.plant.actuated == (True, False) and cfg.signals.u_max == (10.0, 4.0)
    cfg = load_config(["experiment=double_pendulum"])
    assert cfg.plant == dp.DoublePendulumConfig() and cfg.steps == 200
    assert cfg.agent.goal_mean == (0.5, 0.5) and cfg.condition_names == ("coupled", "uncoupled", "shared_controls", "zero")


def test_lqg_refuses_the_nonlinear_plant_clearly():
    with pytest.raises(ConfigError, match=r"condition lqg = 'double_pendulum': needs a linear plant"):
        load_config(["plant=double_pendulum", *GOAL, "conditions=[lqg]"])


@pytest.fixture(scope="module")
def full_run():
    """The coupled agents on the full plant (the zero condition's run is in the acrobot test: compiling
    each condition's program takes most of this file's time)."""
    cfg = load_config(["plant=double_pendulum", *GOAL, *SMALL, "conditions=[coupled]", "mc.chunk_size=64"])
    return cfg, mc.run(cfg)


def assert_identical(a, b):
    assert a.keys() == b.keys()
    for c in a:
        for key in a[c].summaries:
            np.testing.assert_array_equal(a[c].summaries[key], b[c].summaries[key], err_msg=f"{c} {key}")
        for f in a[c].kept:
            np.testing.assert_array_equal(getattr(a[c].kept, f), getattr(b[c].kept, f), err_msg=f"{c} {f}")


def test_run_is_bit_identical_for_any_chunk_size(full_run):
    cfg, ref = full_run
    assert np.abs(ref["coupled"].kept.z).max() > 0.01  # the agents moved it
    for size in (7,):
        assert_identical(ref, mc.run(dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, chunk_size=size))))


@pytest.mark.slow
def test_run_is_bit_identical_on_one_and_three_host_devices(tmp_path):
    code = (
        "import sys, jax, numpy as np, carx_jax; from carx_jax import montecarlo as mc\n"
        "assert jax.local_device_count() == int(sys.argv[1])\n"
        "r = mc.run(carx_jax.load_config(sys.argv[3:]))\n"
        "np.savez(sys.argv[2], **{f'{c}_{k}': v for c, x in r.items() for k, v in x.summaries.items()},"
        " **{f'{c}_{f}': v for c, x in r.items() for f, v in x.kept.items()})\n"
    )
    out = {}
    overrides = ["plant=double_pendulum", *GOAL, *SMALL, "conditions=[coupled,zero]", "mc.chunk_size=20"]
    for n in (1, 3):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={n}", "JAX_PLATFORMS": "cpu"}
        path = str(tmp_path / f"dev{n}.npz")
        res = subprocess.run([sys.executable, "-c", code, str(n), path, *overrides], env=env, capture_output=True,
                             text=True)
        assert res.returncode == 0, res.stderr
        out[n] = np.load(path)
    assert sorted(out[1].files) == sorted(out[3].files)
    for key in out[1].files:
        np.testing.assert_array_equal(out[1][key], out[3][key], err_msg=key)


def test_acrobot_runs_the_fixed_conditions_and_ignores_the_shoulder():
    """The engine records the control the controller chose (u), the plant applies 0.0 at the shoulder:
    constant u = (1, 2) moves the acrobot exactly as u = (0, 2) does."""
    base = ["plant=acrobot", *GOAL, *SMALL, "episodes=8", "mc.keep_trajectories=8"]
    cfg = load_config([*base, "conditions=[zero,{name:push,preset:constant,settings:{u:[1.0,2.0]}},"
                       "{name:elbow,preset:constant,settings:{u:[0.0,2.0]}}]"])
    r = mc.run(cfg)
    assert np.all(r["zero"].kept.u == 0.0) and np.abs(r["zero"].kept.z).max() < 1e-12  # at rest it stays at rest
    assert np.all(r["push"].kept.u[..., 0] == 1.0) and np.all(r["elbow"].kept.u[..., 0] == 0.0)
    np.testing.assert_array_equal(r["push"].kept.z, r["elbow"].kept.z)
    np.testing.assert_array_equal(r["push"].kept.y, r["elbow"].kept.y)
    assert np.abs(r["elbow"].kept.z).max() > 0.05  # the elbow motor moved it


# --------------------------------------------------------------------------- bad input

BAD = [
    (["plant.mass=[1.0,0.0]"], "plant.mass[1]", "must be > 0"),
    (["plant.mass=[1.0,1.0,1.0]"], "plant.mass", "one entry per link (2)"),
    (["plant.length=[-1.0,1.0]"], "plant.length[0]", "must be > 0"),
    (["plant.length=[1.0]"], "plant.length", "one entry per link (2)"),
    (["plant.gravity=0"], "plant.gravity", "must be > 0"),
    (["plant.friction=[0.1,-0.1]"], "plant.friction[1]", "must be >= 0"),
    (["plant.friction=[0.1]"], "plant.friction", "one entry per joint"),
    (["plant.actuated=[true]"], "plant.actuated", "one entry per input (2"),
    (["plant.actuated=[false,false]"], "plant.actuated", "must have at least one motor"),
    (["plant.actuated=[1,0]"], "plant.actuated[0]", "must be true or false"),
    (["plant.init_position=[0.0,0.0,0.0]"], "plant.init_position", "one entry per angle (2)"),
    (["plant.init_velocity=[0.0]"], "plant.init_velocity", "one entry per angle (2)"),
    (["plant.dt=0"], "plant.dt", "must be > 0"),
    (["plant.substeps=0"], "plant.substeps", "must be an integer >= 1"),
    (["plant.u_min=15.0"], "plant.u_min", "must be < plant.u_max (15.0)"),
    (["plant.u_min=[-1.0,3.0]", "plant.u_max=[1.0,2.0]"], "plant.u_min[1]", "must be < plant.u_max (2.0)"),
    (["plant.u_max=[1.0,2.0,3.0]"], "plant.u_max", "a list of 2 numbers (one per input)"),
    (["plant.u_max=fast"], "plant.u_max", "a number (both inputs) or a list of 2 numbers"),
    (["plant.obs_noise_var=-1e-4"], "plant.obs_noise_var", "must be >= 0"),
    (["plant.process_noise_var=-1.0"], "plant.process_noise_var", "must be >= 0"),
    (["plant.integrator=verlet"], "plant.integrator", "must be one of rk4"),
    (["plant.name=pendulum"], "plant.name", "must be one of msd_chain, double_pendulum, acrobot, pendubot"),
]


@pytest.mark.parametrize("overrides,field,allowed", BAD, ids=[b[1] + ":" + b[0][-1] for b in BAD])
def test_bad_value_names_the_field(overrides, field, allowed):
    with pytest.raises(ConfigError) as info:
        load_config(["plant=double_pendulum", *GOAL, "conditions=[zero]", *overrides])
    assert info.value.field == field, str(info.value)
    assert allowed in str(info.value)


def test_a_variant_accepts_only_its_own_name():
    with pytest.raises(ConfigError, match=r"plant.name = 'double_pendulum': must be one of acrobot"):
        dp.AcrobotConfig(name="double_pendulum")
    assert dp.PendubotConfig().name == "pendubot"
