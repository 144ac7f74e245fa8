"""The pid controller: against an independent NumPy loop, closed forms, its checks, and its tuning.

The NumPy oracle below is written from the PID's equations (carx_jax/controllers/pid.py's docstring), not
from its code. It is checked against the engine two ways on injected noise: on the engine's own readings (the
controller alone, step for step, with gains that saturate and wind up), and closing the loop on the plant's
one-step map (every recorded field of the engine's run).
"""

import dataclasses
import pathlib
import re

import jax
import numpy as np
import pytest
import yaml

import carx_jax
from carx_jax import ConfigError, conditions, controllers, episode, plants
from carx_jax.plants import msd

TOL = 1e-12  # engine vs NumPy loop, absolute (values are O(1); 90 steps of round-off stay near 1e-15)
CLOSED_FORM_TOL = 1e-9  # long noise-free runs against a steady state
STEPS = 90
PRESET = pathlib.Path(conditions.preset_dir()) / "pid.yaml"


def pid_config(settings, episodes=1, steps=STEPS, **plant):
    plant_cfg = msd.MSDConfig(**plant)
    n = plant_cfg.n_masses
    goal = (1.0, 2.0, 3.0)[:n] if n <= 3 else tuple(float(i + 1) for i in range(n))
    return carx_jax.ExperimentConfig(
        episodes=episodes, steps=steps, plant=plant_cfg,
        agent=dataclasses.replace(carx_jax.AgentConfig(), goal_mean=goal, goal_var=(1.0,) * n),
        conditions=({"name": "pid", "controller": "pid", "settings": settings},))


class NumpyPID:
    """The PIDs of one episode, one reading at a time, in plain Python floats (the oracle).

    ``anti_windup=False`` always integrates, ``clip=False`` returns the unclipped output, and ``kick=True``
    takes y_0 = 0 (a derivative at the first step): the mutations that the positive controls check."""

    def __init__(self, gains, goal, lo, hi, dt, *, anti_windup=True, clip=True, kick=False):
        n = len(goal)
        self.kp, self.ki, self.kd = (np.broadcast_to(np.asarray(gains[g], float), (n,)) for g in ("kp", "ki", "kd"))
        self.goal, self.lo, self.hi, self.dt = np.asarray(goal, float), lo, hi, dt
        self.anti_windup, self.clip, self.kick = anti_windup, clip, kick
        self.integral, self.y_prev = np.zeros(n), None

    def step(self, y):
        """u, error, integral, held, clipped for the reading ``y``."""
        if self.y_prev is None:
            self.y_prev = np.zeros_like(y) if self.kick else y.copy()
        n = len(y)
        u, e_out, held_out, clipped = np.zeros(n), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool)
        for i in range(n):
            e = self.goal[i] - y[i]
            deriv = -(y[i] - self.y_prev[i]) / self.dt
            trial = self.integral[i] + e * self.dt
            v = self.kp[i] * e + self.ki[i] * trial + self.kd[i] * deriv
            held = self.anti_windup and ((v > self.hi and e > 0) or (v < self.lo and e < 0))
            if not held:
                self.integral[i] = trial
            raw = self.kp[i] * e + self.ki[i] * self.integral[i] + self.kd[i] * deriv
            u[i] = min(max(raw, self.lo), self.hi) if self.clip else raw
            e_out[i], held_out[i], clipped[i] = e, held, u[i] != raw or not self.lo <= raw <= self.hi
        self.y_prev = y.copy()
        return u, e_out, self.integral.copy(), held_out, clipped


FIELDS = ("u", "error", "integral", "held", "clipped")


def oracle(cfg, gains, **mutation):
    return NumpyPID(gains, cfg.agent.goal_mean, cfg.plant.u_min, cfg.plant.u_max, cfg.plant.step_seconds, **mutation)


def numpy_controls(cfg, gains, readings, **mutation):
    """The oracle PIDs on given readings (episodes, steps, n): each of FIELDS, (episodes, steps, n)."""
    out = {f: np.zeros(readings.shape) for f in FIELDS}
    for ep in range(readings.shape[0]):
        pid = oracle(cfg, gains, **mutation)
        for k in range(readings.shape[1]):
            for f, v in zip(FIELDS, pid.step(readings[ep, k])):
                out[f][ep, k] = v
    return out


def numpy_closed_loop(cfg, gains, noise):
    """The oracle PIDs closing the loop on the plant's one-step map: y and FIELDS, (episodes, steps, n).

    The map is the engine's own (msd.discretize; MSDConfig.linear_model() equals it to ~4e-15, which an
    oscillating loop would amplify past TOL), so the comparison isolates the controller and the loop."""
    model = cfg.plant.linear_model()
    step_map = msd.discretize(plants.build(cfg.plant, np.float64).params, integrator=cfg.plant.integrator,
                              substeps=cfg.plant.substeps)
    phi, gamma = np.asarray(step_map.phi), np.asarray(step_map.gamma)
    lo, hi, sd = cfg.plant.u_min, cfg.plant.u_max, np.sqrt(model.obs_noise_var)
    steps = noise.shape[1] - 1
    out = {f: np.zeros((noise.shape[0], steps, noise.shape[2])) for f in ("y",) + FIELDS}
    for ep in range(noise.shape[0]):
        pid = oracle(cfg, gains)
        x = model.x0.copy()
        y = model.c @ x + sd * noise[ep, 0]
        for k in range(steps):
            out["y"][ep, k] = y
            for f, v in zip(FIELDS, pid.step(y)):
                out[f][ep, k] = v
            x = phi @ x + gamma @ np.clip(out["u"][ep, k], lo, hi)
            y = model.c @ x + sd * noise[ep, k + 1]
    return out


# Gains that saturate both inputs, wind the integrators up against the limits and come back inside: an
# oscillating loop (the sampled plant is hard to control), so the controller is checked on the engine's own
# readings, step for step, where no round-off is amplified.
HARD = {"kp": [2.0, 1.0], "ki": [0.5, 0.8], "kd": [0.3, 1.0]}
# Gentle gains (near the tuned ones) with a stable loop that still clips input 2 and holds its integrator
# (the goal needs u_2 = 1, its upper limit): the closed loop is checked against the NumPy loop.
GENTLE = {"kp": [0.09, 0.16], "ki": [0.0076, 0.27], "kd": [0.2, 1.66]}


@pytest.fixture(scope="module")
def hard_run():
    cfg = pid_config(HARD, episodes=4, obs_noise_var=1e-2)  # noise large enough for the derivative to matter
    noise = np.random.default_rng(11).standard_normal((4, STEPS + 1, 2))
    return cfg, noise, episode.rollout_condition(cfg, "pid", noise)


def test_the_pid_step_matches_the_numpy_oracle_on_the_engines_readings(hard_run):
    cfg, _, got = hard_run
    want = numpy_controls(cfg, HARD, got["y"])
    for f in ("u", "error", "integral"):
        np.testing.assert_allclose(got[f], want[f], rtol=0, atol=TOL, err_msg=f)
    # the case exercises what it claims to, on both outputs: holds, clips, and unclipped steps
    assert np.all(want["held"].sum(axis=(0, 1)) >= 5) and np.all(want["clipped"].sum(axis=(0, 1)) >= 10)
    assert np.all((~want["clipped"].astype(bool)).sum(axis=(0, 1)) >= 10)
    np.testing.assert_array_equal(got["u"], np.clip(got["u"], cfg.plant.u_min, cfg.plant.u_max))


@pytest.mark.parametrize("obs_noise_var", [1e-5, 1e-3])
def test_the_closed_loop_matches_the_numpy_loop(obs_noise_var):
    cfg = pid_config(GENTLE, episodes=4, obs_noise_var=obs_noise_var)
    noise = np.random.default_rng(12).standard_normal((4, STEPS + 1, 2))
    got = episode.rollout_condition(cfg, "pid", noise)
    want = numpy_closed_loop(cfg, GENTLE, noise)
    for f in ("y", "u", "error", "integral"):
        np.testing.assert_allclose(got[f], want[f], rtol=0, atol=TOL, err_msg=f)
    assert want["held"][..., 1].sum() >= 5 and want["clipped"][..., 1].sum() >= 5


@pytest.mark.parametrize("mutation", ["anti_windup", "clip"])
def test_the_oracle_sees_each_feature(hard_run, mutation):
    """Positive controls: without anti-windup or without clipping, the oracle is far from the engine, so the
    match above tests them (the derivative kick's control is in the pure-D test below)."""
    cfg, _, got = hard_run
    wrong = numpy_controls(cfg, HARD, got["y"], **{mutation: False})
    assert np.max(np.abs(got["u"] - wrong["u"])) > 1e-3


def test_the_step_without_jit_agrees_with_the_engine(hard_run):
    """The controller's own step, called eagerly on the engine's readings, gives the engine's controls."""
    cfg, _, got = hard_run
    ctrl = controllers.build("pid", cfg.settings("pid"), cfg.context("pid"))
    with jax.disable_jit():
        state = ctrl.init(ctrl.params, jax.numpy.asarray(got["y"][0, 0]))
        for k in range(STEPS):
            state, u, info = ctrl.step(ctrl.params, state, jax.numpy.asarray(got["y"][0, k]), None)
            np.testing.assert_allclose(np.asarray(u), got["u"][0, k], rtol=0, atol=TOL)
            np.testing.assert_allclose(np.asarray(info.integral), got["integral"][0, k], rtol=0, atol=TOL)


def test_first_step_has_no_derivative_and_a_single_gain_serves_every_output():
    cfg = pid_config({"kp": [0.0], "ki": [0.0], "kd": [5.0]}, obs_noise_var=1e-2)
    noise = np.random.default_rng(3).standard_normal((1, STEPS + 1, 2))
    got = episode.rollout_condition(cfg, "pid", noise)
    np.testing.assert_array_equal(got["u"][0, 0], 0.0)  # pure D: nothing to act on at the first reading
    assert np.all(np.abs(got["u"][0, 1]) > 1e-3)
    want = numpy_controls(cfg, {"kp": 0.0, "ki": 0.0, "kd": 5.0}, got["y"])
    np.testing.assert_allclose(got["u"], want["u"], rtol=0, atol=TOL)
    kicked = numpy_controls(cfg, {"kp": 0.0, "ki": 0.0, "kd": 5.0}, got["y"], kick=True)
    assert np.all(np.abs(kicked["u"][0, 0]) > 1e-3)  # positive control: y_0 = 0 would kick at the first step


@pytest.mark.parametrize("k,kp", [(1.0, 0.5), (2.0, 1.5)])
def test_p_control_of_one_mass_settles_at_the_closed_form_error(k, kp):
    """u = kp e on z'' = -c z' - k z + u: at rest k z = kp (m* - z), so e_ss = m* / (1 + kp / k)."""
    cfg = pid_config({"kp": [kp]}, steps=300, mass=(1.0,), damping=(2.0,), stiffness=(k,), init_position=(0.0,),
                     init_velocity=(0.0,), obs_noise_var=0.0)
    got = episode.rollout_condition(cfg, "pid", np.zeros((1, 301, 1)))
    e_ss = 1.0 / (1.0 + kp / k)
    np.testing.assert_allclose(got["error"][0, -1], e_ss, rtol=0, atol=CLOSED_FORM_TOL)
    np.testing.assert_allclose(got["u"][0, -1], kp * e_ss, rtol=0, atol=CLOSED_FORM_TOL)
    assert abs(got["error"][0, 0, 0] - e_ss) > 0.3  # not there from the start (e_1 = m* = 1)


@pytest.mark.parametrize("k,kp,ki", [(1.0, 0.5, 0.2), (0.5, 0.8, 0.2)])  # u_ss = k m* within the limits
def test_integral_action_takes_the_error_to_zero(k, kp, ki):
    """With I the steady state needs e = 0, and the integral holds the static force: ki I_ss = k m*."""
    cfg = pid_config({"kp": [kp], "ki": [ki]}, steps=300, mass=(1.0,), damping=(2.0,), stiffness=(k,),
                     init_position=(0.0,), init_velocity=(0.0,), obs_noise_var=0.0)
    got = episode.rollout_condition(cfg, "pid", np.zeros((1, 301, 1)))
    np.testing.assert_allclose(got["error"][0, -1], 0.0, rtol=0, atol=CLOSED_FORM_TOL)
    np.testing.assert_allclose(ki * got["integral"][0, -1], k * 1.0, rtol=0, atol=CLOSED_FORM_TOL)


def test_the_declared_info_is_what_the_step_returns():
    cfg = pid_config(HARD)
    ctrl = controllers.build("pid", cfg.settings("pid"), cfg.context("pid"))
    y0 = jax.ShapeDtypeStruct((2,), np.float64)
    state = jax.eval_shape(ctrl.init, ctrl.params, y0)
    _, u, info = jax.eval_shape(ctrl.step, ctrl.params, state, y0, None)
    assert info._asdict() == ctrl.info and u.shape == (2,)
    assert ctrl.summary_fields == ()  # no predictive distribution: no surprise
    assert all(isinstance(leaf, np.ndarray) for leaf in jax.tree.leaves(ctrl.params))  # host arrays


def _ctx(drives, n_inputs):
    sig = plants.Signals(outputs=("a", "b"), inputs=tuple(f"f{j}" for j in range(n_inputs)), drives=drives,
                         u_min=(-1.0,) * n_inputs, u_max=(1.0,) * n_inputs, step_seconds=1.0)
    return controllers.Context(signals=sig, goal_mean=(1.0, 2.0), goal_var=(1.0, 1.0), steps=5, dtype="float64",
                               where="condition p")


def test_passive_agents_and_shared_inputs_are_refused():
    from carx_jax.controllers.pid import PIDConfig, build

    with pytest.raises(ConfigError, match=r"^condition p = 'pid': outputs \[1\] have no motor"):
        build(PIDConfig(), _ctx((0, None), 1))
    with pytest.raises(ConfigError, match=r"^condition p = 'pid': needs a different input for every output"):
        build(PIDConfig(), _ctx((0, 0), 1))
    ctrl = build(PIDConfig(kp=(1.0,)), _ctx((1, 0), 2))  # any distinct inputs will do
    _, u, _ = ctrl.step(ctrl.params, ctrl.init(ctrl.params, np.zeros(2)), np.zeros(2), None)
    np.testing.assert_array_equal(np.asarray(u), [1.0, 1.0])  # output 1 (error 2, clipped) drives input 0


# --------------------------------------------------------------------------- the tuning


def _committed():
    cond = conditions.resolve("pid", "test")
    text = PRESET.read_text()
    value = float(re.search(r"\(([0-9.]+) at these gains\)", text).group(1))
    return cond.settings, value, text


def test_the_preset_holds_the_tuned_gains_and_names_the_command():
    settings, _, text = _committed()
    from carx_jax import tune_pid

    assert tune_pid.COMMAND in text and "seed 1" in text
    assert set(settings) == {"kp", "ki", "kd"} and all(len(v) == 2 for v in settings.values())
    cfg = carx_jax.load_config(["conditions=[coupled,pid]"])
    assert cfg.settings("pid") == carx_jax.controllers.entry("pid").settings(**{k: tuple(v) for k, v in
                                                                                settings.items()})


def test_the_committed_gains_are_a_local_optimum_of_the_tuning_objective():
    """On the tuning episodes (seed 1), the committed gains score what the preset says, and no gain set one
    final compass step away scores better (where the search stopped)."""
    from carx_jax import tune_pid

    settings, value, _ = _committed()
    x = np.log10(np.concatenate([settings[g] for g in tune_pid.GAINS]))
    eye = np.eye(x.size) * tune_pid.MIN_STEP * np.log10(2.0)
    n = len(settings["kp"])
    lo = np.repeat([np.log10(tune_pid.BOUNDS[g][0]) for g in tune_pid.GAINS], n)
    hi = np.repeat([np.log10(tune_pid.BOUNDS[g][1]) for g in tune_pid.GAINS], n)
    cand = np.concatenate([x[None], tune_pid._snap(x + np.concatenate([eye, -eye]), lo, hi)])
    f = tune_pid.objective(tune_pid.base_config(), cand)
    assert f[0] == pytest.approx(value, abs=5e-7)
    assert np.all(f[0] <= f[1:])
    assert np.all(np.isfinite(f)) and len(set(f.round(12))) > 2  # the neighbours do differ


def test_a_reduced_search_is_deterministic():
    from carx_jax import tune_pid

    # 12 gain sets per engine call, as in the compass search: one compiled program serves both stages
    kw = {"episodes": 8, "samples": 24, "batch": 12, "min_step": 0.5}
    a, b = tune_pid.tune(**kw), tune_pid.tune(**kw)
    assert a.gains == b.gains and a.objective == b.objective and a.evaluations == b.evaluations
    assert a.objective <= a.random_best
    with pytest.raises(ConfigError, match="^seed = 0: must not be 0"):
        tune_pid.base_config(seed=0)


@pytest.mark.slow
def test_rerunning_the_tuning_gives_the_committed_preset():
    """The full procedure (about 25 s) gives the committed file, gains and objective, exactly."""
    from carx_jax import tune_pid

    result = tune_pid.tune()
    settings, _, text = _committed()
    assert {k: list(v) for k, v in result.gains.items()} == settings
    assert tune_pid.preset_text(result) == text
    assert yaml.safe_load(text)["settings"] == settings
