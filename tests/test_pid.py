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


@pytest.mark.parametrize("kp", [0.3, 4.0])  # 4.0 saturates both inputs at the first reading
def test_the_first_control_is_kp_times_the_error_clipped(kp):
    """No integral yet (I_0 = 0, and ki = 0) and no derivative at the first reading: u_1 = clip(kp (m* - y_1))."""
    cfg = pid_config({"kp": [kp], "kd": [3.0]}, obs_noise_var=1e-2)
    noise = np.random.default_rng(5).standard_normal((3, STEPS + 1, 2))
    got = episode.rollout_condition(cfg, "pid", noise)
    raw = kp * (np.asarray(cfg.agent.goal_mean) - got["y"][:, 0])
    np.testing.assert_allclose(got["u"][:, 0], np.clip(raw, cfg.plant.u_min, cfg.plant.u_max), rtol=0, atol=TOL)
    assert np.all(np.abs(raw) > 1.0) if kp > 1 else np.all(np.abs(raw) < 1.0)  # clipped, or not, as claimed


def _step_through(ctrl, readings):
    """The controller on a sequence of readings (no plant): u and the integral after each, (steps, outputs)."""
    state = ctrl.init(ctrl.params, np.asarray(readings[0]))
    us, integrals = [], []
    for y in readings:
        state, u, info = ctrl.step(ctrl.params, state, np.asarray(y), None)
        us.append(np.asarray(u))
        integrals.append(np.asarray(info.integral))
    return np.array(us), np.array(integrals)


def test_anti_windup_holds_the_integral_while_saturated_and_releases_it_when_the_error_turns():
    """Closed forms on held readings (dt = 1, limits +-1, goals (1, 2), kd = 0).

    Output 1 (kp 0.5, ki 0.15) at y = 0, e = 1: I_k = k while 0.5 + 0.15 k <= 1, so the integral stops at 3
    (u = 0.95, inside the limit) instead of growing by 1 a step. Output 2 (kp 0.5, ki 0.4) at y = 10, e = -8:
    past the lower limit from the start, so I stays 0 and u = -1. After 20 such readings the error turns
    (y = (1.1, 1.9)): both integrate again at once, I = (2.9, 0.1), and u = kp e + ki I at that very step;
    without anti-windup output 1 would carry I = 19.9 and stay at its limit for many steps."""
    from carx_jax.controllers.pid import PIDConfig, build

    ctrl = build(PIDConfig(kp=(0.5,), ki=(0.15, 0.4), kd=(0.0,)), _ctx((0, 1), 2))
    readings = [(0.0, 10.0)] * 20 + [(1.1, 1.9)]
    u, integral = _step_through(ctrl, readings)
    np.testing.assert_allclose(integral[:3, 0], [1.0, 2.0, 3.0], rtol=0, atol=TOL)
    np.testing.assert_allclose(integral[3:20], np.broadcast_to([3.0, 0.0], (17, 2)), rtol=0, atol=TOL)
    np.testing.assert_allclose(u[3:20], np.broadcast_to([0.95, -1.0], (17, 2)), rtol=0, atol=TOL)
    np.testing.assert_allclose(integral[20], [2.9, 0.1], rtol=0, atol=TOL)
    np.testing.assert_allclose(u[20], [0.5 * -0.1 + 0.15 * 2.9, 0.5 * 0.1 + 0.4 * 0.1], rtol=0, atol=TOL)
    # positive control: the same readings through the oracle without anti-windup
    wound = NumpyPID({"kp": 0.5, "ki": [0.15, 0.4], "kd": 0.0}, (1.0, 2.0), -1.0, 1.0, 1.0, anti_windup=False)
    last = [wound.step(np.asarray(y, float)) for y in readings][-1]
    assert last[0][0] == 1.0 and abs(last[2][0] - 19.9) < TOL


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


def test_passive_outputs_get_no_pid_and_shared_inputs_are_refused():
    from carx_jax.controllers.pid import PIDConfig, build

    # output 0 has no motor: only output 1's PID runs, on input 0 (error 2 - 0, kp 0.3: u = 0.6)
    ctrl = build(PIDConfig(kp=(5.0, 0.3), ki=(0.0,), kd=(0.0,)), _ctx((None, 0), 1))
    _, u, _ = ctrl.step(ctrl.params, ctrl.init(ctrl.params, np.zeros(2)), np.zeros(2), None)
    np.testing.assert_allclose(np.asarray(u), [0.6], rtol=1e-15)
    with pytest.raises(ConfigError, match=r"^condition p = 'pid': the plant's outputs have no motor at all"):
        build(PIDConfig(), _ctx((None, None), 1))
    with pytest.raises(ConfigError, match=r"^condition p = 'pid': needs a different input for every output"):
        build(PIDConfig(), _ctx((0, 0), 1))
    ctrl = build(PIDConfig(kp=(1.0,)), _ctx((1, 0), 2))  # any distinct inputs will do
    _, u, _ = ctrl.step(ctrl.params, ctrl.init(ctrl.params, np.zeros(2)), np.zeros(2), None)
    np.testing.assert_array_equal(np.asarray(u), [1.0, 1.0])  # output 1 (error 2, clipped) drives input 0


# --------------------------------------------------------------------------- the tuning


# The presets tune_pid wrote, and how many outputs each plant has: the paper's, the 3-mass chain
# (configs/experiment/baselines_chain3.yaml) and the published code's (experiment=published_code).
PRESETS = {"pid": 2, "pid_chain3": 3, "pid_published": 2}


def _committed(name="pid"):
    from carx_jax import tune_pid

    cond = conditions.resolve(name, "test")
    text = (pathlib.Path(conditions.preset_dir()) / f"{name}.yaml").read_text()
    value = float(re.search(r"\(([0-9.]+) at these gains\)", text).group(1))
    return cond.settings, value, text, tune_pid.recorded_settings(text)


@pytest.mark.parametrize("name", PRESETS)
def test_the_preset_holds_the_tuned_gains_and_names_the_command(name):
    from carx_jax import tune_pid

    settings, _, text, recorded = _committed(name)
    assert f"#   {tune_pid.command(name, recorded)}\n" in text and "seed 1 " in text
    assert recorded["seed"] != 0 and recorded["episodes"] == tune_pid.EPISODES
    assert set(settings) == {"kp", "ki", "kd"} and all(len(v) == PRESETS[name] for v in settings.values())
    cfg = tune_pid.base_config(recorded["overrides"])  # the preset builds on the plant it was tuned for
    assert cfg.signals.n_outputs == PRESETS[name]
    cfg = dataclasses.replace(cfg, conditions=(conditions.resolve(name, "test"),))
    assert cfg.settings(name) == controllers.entry("pid").settings(**{k: tuple(v) for k, v in settings.items()})
    controllers.build("pid", cfg.settings(name), cfg.context(name))


def test_the_chain_and_published_presets_tune_the_plants_of_the_baselines_experiments():
    """pid_chain3's overrides are exactly baselines_chain3.yaml's plant and goals; pid_published's plant is
    the published code's (its legacy integrator)."""
    from carx_jax import tune_pid

    chain = yaml.safe_load((pathlib.Path(conditions.config_dir()) / "experiment" / "baselines_chain3.yaml").read_text())
    want = {f"{sec}.{k}": v for sec in ("plant", "agent") for k, v in chain[sec].items()}
    got = {}
    for o in _committed("pid_chain3")[3]["overrides"]:
        key, value = o.split("=", 1)
        got[key] = yaml.safe_load(value)
    assert got == want
    published = tune_pid.base_config(_committed("pid_published")[3]["overrides"])
    assert published.plant.integrator == "legacy" and tune_pid.base_config().plant.integrator != "legacy"


@pytest.mark.parametrize("name", PRESETS)
def test_the_committed_gains_are_a_local_optimum_of_the_tuning_objective(name):
    """On the tuning episodes (seed 1), the committed gains score what the preset says, and no gain set one
    final compass step away scores better (where the search stopped). 2-4 s each."""
    from carx_jax import tune_pid

    settings, value, _, recorded = _committed(name)
    x = np.log10(np.concatenate([settings[g] for g in tune_pid.GAINS]))
    eye = np.eye(x.size) * recorded["min_step"] * np.log10(2.0)
    n = len(settings["kp"])
    lo = np.repeat([np.log10(tune_pid.BOUNDS[g][0]) for g in tune_pid.GAINS], n)
    hi = np.repeat([np.log10(tune_pid.BOUNDS[g][1]) for g in tune_pid.GAINS], n)
    cand = np.concatenate([x[None], tune_pid._snap(x + np.concatenate([eye, -eye]), lo, hi)])
    cfg = tune_pid.base_config(recorded["overrides"], recorded["episodes"], recorded["seed"])
    f = tune_pid.objective(cfg, cand)
    assert f[0] == pytest.approx(value, abs=5e-7)
    assert np.all(f[0] <= f[1:])
    assert np.all(np.isfinite(f)) and len(set(f.round(12))) > 2  # the neighbours do differ


# A reduced search (8 episodes, 24 random gain sets, compass steps down to 2**0.5) and what it gave when the
# presets were tuned: 12 gain sets per engine call, as in its compass search, so one compiled program serves
# both stages. The full search takes 30 s to minutes, so it is the slow test at the end.
REDUCED = {"episodes": 8, "samples": 24, "batch": 12, "min_step": 0.5}
REDUCED_GAINS = {"kp": (0.164, 0.0788), "ki": (0.00281, 0.21), "kd": (0.222, 1.04)}
REDUCED_OBJECTIVE = 1.889609899021922


def test_a_reduced_search_is_deterministic_and_gives_its_recorded_gains():
    from carx_jax import tune_pid

    a, b = tune_pid.tune(**REDUCED), tune_pid.tune(**REDUCED)
    assert a.gains == b.gains and a.objective == b.objective and a.evaluations == b.evaluations
    assert a.gains == REDUCED_GAINS
    assert a.objective == pytest.approx(REDUCED_OBJECTIVE, rel=0, abs=1e-12)
    assert a.objective < a.random_best and a.rounds >= 3  # the compass stage moved from the random best
    with pytest.raises(ConfigError, match="^seed = 0: must not be 0"):
        tune_pid.base_config(seed=0)


def test_the_command_line_writes_the_preset_it_names(tmp_path, monkeypatch):
    """``--write --preset NAME overrides...`` writes configs/condition/NAME.yaml whose header reruns it."""
    from carx_jax import tune_pid

    monkeypatch.setattr(tune_pid, "preset_path", lambda name: tmp_path / f"{name}.yaml")
    monkeypatch.setattr("carx_jax.engine.process.split_host_devices", lambda: None)  # JAX runs already
    argv = ["--write", "--preset", "pid_small", "--episodes", "8", "--samples", "12", "--min-step", "1.0",
            "plant.obs_noise_var=0.001"]
    assert tune_pid.main(argv) == 0
    text = (tmp_path / "pid_small.yaml").read_text()
    recorded = tune_pid.recorded_settings(text)
    assert recorded == {"overrides": ("plant.obs_noise_var=0.001",), "episodes": 8, "samples": 12, "seed": 1,
                        "search_seed": 0, "min_step": 1.0}
    assert f"#   {tune_pid.COMMAND} --preset pid_small --episodes 8 --samples 12 --min-step 1.0 " \
           "plant.obs_noise_var=0.001\n" in text
    assert yaml.safe_load(text)["controller"] == "pid"
    assert tune_pid.main(["--write", "--preset", "../x", "--episodes", "8"]) == 2  # a preset name, not a path
    assert not list(tmp_path.parent.glob("x.yaml"))


@pytest.mark.slow
@pytest.mark.parametrize("name", PRESETS)
def test_rerunning_the_tuning_gives_the_committed_preset(name):
    """The full procedure with the settings the preset records gives the committed file, gains and objective,
    exactly (on 2 CPU cores: pid 28 s, pid_chain3 64 s, pid_published 32 s)."""
    from carx_jax import tune_pid

    settings, _, text, recorded = _committed(name)
    result = tune_pid.tune(**recorded)
    assert {k: list(v) for k, v in result.gains.items()} == settings
    assert tune_pid.preset_text(result, name) == text
