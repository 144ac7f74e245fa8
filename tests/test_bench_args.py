"""The benchmark's command-line entries that decide what is timed (nothing is timed here)."""

import pytest

from carx_jax import bench, bench_cli


def test_a_condition_entry_may_name_its_chunk_size():
    assert bench._condition_entry("lqg") == ("lqg", None)
    assert bench._condition_entry("lqg@5000") == ("lqg", 5000)


@pytest.mark.parametrize("entry", ["lqg@", "lqg@x", "lqg@0", "lqg@-5", "lqg@2.5"])
def test_a_bad_chunk_in_a_condition_entry_is_named(entry):
    with pytest.raises(SystemExit) as err:
        bench._condition_entry(entry)
    assert repr(entry) in str(err.value) and "integer >= 1" in str(err.value)


def test_a_survey_times_planning_presets_on_fewer_episodes(monkeypatch, capsys):
    """``--conditions all`` caps the presets that plan ahead (minutes a call at 20 000 episodes); a
    one-step preset, or one named on its own, runs the episodes asked for."""
    timed = []
    monkeypatch.setattr(bench, "first_and_warm", lambda cfg, best_of=1: timed.append(cfg.episodes) or (1.0, 0.5))
    rows = bench.time_conditions(["coupled", "planning"], 20_000, plan_episodes=bench.SURVEY_PLAN_EPISODES)
    assert timed == [20_000, 1000] and [r["episodes"] for r in rows] == [20_000, 1000]
    assert rows[1]["episodes_per_s"] == 2000.0
    assert "planning: plans 3 steps ahead, timed on 1000 episodes" in capsys.readouterr().out
    timed.clear()
    bench.time_conditions(["planning"], 20_000)
    assert timed == [20_000]


def test_the_horizon_target_runs_issue_10s_case_in_a_new_process(monkeypatch, tmp_path, capsys):
    """``--horizon-target``: H = 5 Newton with Jacobi x 3, 10 000 episodes per condition, once in a new
    process (stubbed here: nothing is timed), judged against 60 s and written to horizon_target.json."""
    import json

    from carx_jax import bench_variants

    runs = []
    monkeypatch.setattr(bench_cli, "split_host_devices", lambda: None)  # leave this process's XLA_FLAGS alone
    monkeypatch.setattr(bench_variants, "new_process", lambda over, n: runs.append((over, n)) or 359.0)
    assert bench.main(["--horizon-target", "--out", str(tmp_path)]) == 0
    assert runs == [(["agent.optimizer=newton", "agent.horizon=5"], 10_000)]
    row = json.loads((tmp_path / "horizon_target.json").read_text())["horizon_target"]
    assert row["conditions"] == ["coupled", "uncoupled"] and row["target_s"] == 60.0
    assert row["episodes_per_s"] == 20_000 / 359.0
    assert "not met, 6.0x over" in capsys.readouterr().out
    monkeypatch.setattr(bench_variants, "new_process", lambda over, n: runs.append((over, n)) or 1.0)
    bench.main(["--horizon-target", "--target-episodes", "50", "--out", str(tmp_path)])
    assert runs[-1][1] == 50 and "the target is for 10000 episodes" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench.main(["--horizon-target", "--target-episodes", "0", "--out", str(tmp_path)])
    assert "--target-episodes: 0 is not an integer >= 1" in capsys.readouterr().err
    # an opt-in speed setting judged against the same target, in a file of its own
    before = (tmp_path / "horizon_target.json").read_bytes()
    monkeypatch.setattr(bench_variants, "new_process", lambda over, n: runs.append((over, n)) or 162.0)
    assert bench.main(["--horizon-target", "--target-overrides", "agent.nested.steps=4", "--out", str(tmp_path)]) == 0
    assert runs[-1] == (["agent.optimizer=newton", "agent.horizon=5", "agent.nested.steps=4"], 10_000)
    variant = json.loads((tmp_path / "horizon_target_variant.json").read_text())["horizon_target"]
    assert variant["case"] == "H = 5, newton, jacobi x 3, agent.nested.steps=4" and variant["new_process_s"] == 162.0
    assert (tmp_path / "horizon_target.json").read_bytes() == before
    assert "not met, 2.7x over" in capsys.readouterr().out
    count = len(runs)
    with pytest.raises(SystemExit):
        bench.main(["--horizon-target", "--target-overrides", "agent.nested.steps=0", "--out", str(tmp_path)])
    assert "--target-overrides: agent.nested.steps" in capsys.readouterr().err and len(runs) == count


def test_the_float32_drift_compares_the_two_precisions_on_the_same_noise():
    """bench_drift.horizon_drift (``--only-drift``): float32 really runs in float32, so its controls
    part from float64's (docs/reliability.md: in every episode), and the row says where and how far."""
    import math

    from carx_jax import bench_drift

    (row,) = bench_drift.horizon_drift(steps_list=(12,), episodes=8, kept=4)
    assert row["steps"] == 12 and row["episodes_per_condition"] == 8
    assert 0.0 < row["share_episodes_controls_differ"] <= 1.0 and 0.0 < row["share_controls_differ"] <= 1.0
    assert 1 <= row["median_first_differing_step"] <= 12
    worst = row["largest_statistic_change"]
    assert worst["statistic"].split("/")[0] in ("coupled", "uncoupled") and worst["abs"] > 0
    assert math.isfinite(worst["float64"])
    assert row["diverged"] == {d: {"coupled": 0, "uncoupled": 0} for d in ("float64", "float32")}


def test_the_gpu_report_refuses_a_machine_without_one_before_anything_runs(monkeypatch, tmp_path, capsys):
    """``--gpu-report`` on a CPU: one clear line and no file, unless ``--allow-cpu``; bad sizes are named."""
    monkeypatch.setattr(bench_cli, "split_host_devices", lambda: None)
    monkeypatch.setattr(bench, "first_and_warm", lambda *a, **k: pytest.fail("nothing may be timed"))
    with pytest.raises(SystemExit):
        bench.main(["--gpu-report", "--out", str(tmp_path)])
    assert "--gpu-report: no GPU here: JAX's default backend is 'cpu'" in capsys.readouterr().err
    for flag, value in (("--gpu-sizes", "1000,1e4"), ("--gpu-planning-sizes", "0"), ("--gpu-sizes", "")):
        with pytest.raises(SystemExit):
            bench.main(["--gpu-report", "--allow-cpu", flag, value, "--out", str(tmp_path)])
        assert f"{flag}: " in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(["--gpu-report", "--allow-cpu", "--gpu-max-s", "0", "--out", str(tmp_path)])
    assert "--gpu-max-s: 0.0 is not a number of seconds > 0" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_the_gpu_report_times_each_chunk_size_and_stops_a_case_that_grows_too_slow(monkeypatch, tmp_path):
    """bench_gpu.run (stubbed timing): one chunk per condition at each size, rows written after each, a
    case's larger sizes skipped once a warm call passes max_s; a CPU check writes gpu_report_cpu.json,
    never over a GPU's gpu.json."""
    import json

    from carx_jax import bench_gpu

    calls = []

    def fake(cfg, best_of=1, quick_s=5.0):
        calls.append((cfg.episodes, cfg.mc.chunk_size, cfg.agent.horizon, cfg.mc.keep_trajectories))
        return 2.0, cfg.episodes / 1000.0 * (100.0 if cfg.agent.horizon == 5 else 1.0)

    monkeypatch.setattr(bench, "first_and_warm", fake)
    (tmp_path / "gpu.json").write_text("a GPU's figures\n")
    report = bench_gpu.run(tmp_path, {"paper": (1000, 10_000), "planning": (1000, 2000, 4000)}, max_s=150.0,
                           allow_cpu=True)
    assert calls == [(1000, 1000, 1, 0), (10_000, 10_000, 1, 0), (1000, 1000, 5, 0), (2000, 2000, 5, 0)]
    assert (tmp_path / "gpu.json").read_text() == "a GPU's figures\n"
    written = json.loads((tmp_path / "gpu_report_cpu.json").read_text())
    assert written == json.loads(json.dumps(report)) and written["backend"] == "cpu"
    rows = written["rows"]
    assert [r["chunk_episodes"] for r in rows] == [1000, 10_000, 1000, 2000, 4000]
    assert rows[1]["episodes"] == 20_000 and rows[1]["episodes_per_s"] == 20_000 / 10.0
    assert rows[3]["warm_s"] == 200.0 and "skipped" not in rows[3]
    assert rows[4]["skipped"] == "the chunk of 2000 took 200 s warm, over --gpu-max-s 150"


def test_the_newton_bench_refuses_bad_sizes_before_anything_runs(monkeypatch, tmp_path, capsys):
    from carx_jax import bench_newton

    monkeypatch.setattr(bench_newton, "run_in_new_process", lambda *a: pytest.fail("ran"))
    with pytest.raises(SystemExit):
        bench.main(["--newton", "--newton-problems", "0", "--out", str(tmp_path)])
    assert "--newton-problems: 0 is not an integer >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench_newton.main(["--rounds", "0", "--out", str(tmp_path)])
    assert "--rounds: 0 is not an integer >= 1" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_the_newton_bench_sets_one_host_device_and_keeps_other_flags():
    from carx_jax import bench_newton

    env = {"XLA_FLAGS": "--xla_cpu_enable_fast_math=false --xla_force_host_platform_device_count=2"}
    bench_newton._one_device(env)
    assert env["XLA_FLAGS"].split() == ["--xla_cpu_enable_fast_math=false", "--xla_force_host_platform_device_count=1"]
    env = {}
    bench_newton._one_device(env)
    assert env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=1"


def test_the_newton_bench_times_the_planners_own_minimisation(tmp_path):
    """bench_newton.measure on a few problems: the problems are causal (step t holds the first t + 1
    controls only), and the figures are consistent (the iterations cost time and operations; GFlop/s is
    their ratio, the share its ratio to the matrix product's)."""
    import numpy as np

    from carx_jax import bench_newton

    pb, warm = bench_newton.random_problems(4, 5, 7, seed=1)
    later = np.arange(5)[None, :] > np.arange(5)[:, None]
    assert np.all(np.asarray(pb.g)[:, :, later] == 0) and np.all(np.asarray(pb.F)[:, :, later[:, None, :]
                                                                                     .repeat(7, 1)] == 0)
    assert np.any(np.asarray(pb.g)[:, :, ~later] != 0) and warm.shape == (4, 5)
    r = bench_newton.measure(problems=4, rounds=2)
    assert r["problems"] == 4 and r["horizon"] == 5 and r["restarts"] == 6 and r["newton_steps"] == 10
    assert r["flops_per_problem_iteration"] > 100 and r["matmul_gflops"] > 0
    assert r["call_s"]["best"] > 0 and r["no_iterations_s"]["best"] > 0
    per = r["ns_per_problem_iteration"]
    assert r["gflops"] == pytest.approx(r["flops_per_problem_iteration"] / per)
    assert r["share_of_matmul"] == pytest.approx(r["gflops"] / r["matmul_gflops"])
    last = r["batch_last"]
    assert last["problems"] == 4 * 6 and last["batch_last_inside_limits"] and last["max_rel_diff_j"] < 1e-11
    assert last["batch_last_speedup"] == pytest.approx(last["vmap_ns_per_problem_iteration"]
                                                      / last["batch_last_ns_per_problem_iteration"])


@pytest.mark.parametrize("horizon", [1, 3])
def test_the_batch_last_newton_reaches_the_planners_j_and_never_rises(horizon):
    """bench_newton_last.newton_last, the planner's Newton written for a trailing batch axis: on random
    causal problems its plans stay in the box, never end above the start's J, and reach the J of
    vmap(newton) within round-off (J is flat at the minimum: the plans themselves need not agree)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from carx_jax import bench_newton, bench_newton_last
    from carx_jax.agent.optimise import newton
    from carx_jax.agent.problem import causal_prefix, gram, value

    pb, warm = bench_newton.random_problems(40, horizon, 5, seed=horizon)
    prefix = causal_prefix(jax.tree.map(lambda x: x[0], pb))
    gm = jax.vmap(gram)(pb)
    want = jax.vmap(lambda p, g, v: newton(p, v, 10, 10, g, prefix))(pb, gm, warm)
    got = bench_newton_last.newton_last(bench_newton_last.batch_last_inputs(pb, gm), jnp.moveaxis(warm, 0, -1),
                                        10, prefix, 10).T
    j = jax.vmap(value)
    j_got, j_want, j_start = (np.asarray(j(pb, v)) for v in (got, want, warm))
    assert np.all((np.asarray(got) >= np.asarray(pb.lo)) & (np.asarray(got) <= np.asarray(pb.hi)))
    assert np.all(j_got <= j_start)
    np.testing.assert_allclose(j_got, j_want, rtol=1e-11)
    assert np.any(j_got < j_start - 1e-3)  # the iterations did move


def test_the_newton_bench_refuses_a_time_too_small_to_measure(monkeypatch, tmp_path, capsys):
    """Where the calls with the iterations were no slower than those without, there is no figure to give:
    a clear error, and newton.json is neither written nor overwritten."""
    from carx_jax import bench_newton

    assert bench_newton.per_iteration(3.0, 1.0, 4) == pytest.approx(0.5)
    for with_s in (1.0, 0.9):
        with pytest.raises(ValueError, match="no slower than those without"):
            bench_newton.per_iteration(with_s, 1.0, 4)

    def too_fast(*a, **k):
        return bench_newton.per_iteration(1.0, 1.0, 4)

    monkeypatch.setattr(bench_newton, "measure", too_fast)
    monkeypatch.setattr(bench_newton, "_pin_one_core", lambda: None)
    monkeypatch.setattr(bench_newton, "_one_device", lambda: None)
    (tmp_path / "newton.json").write_text("{}")
    assert bench_newton.main(["--out", str(tmp_path)]) == 2
    assert "use --problems of 64 or more" in capsys.readouterr().err
    assert (tmp_path / "newton.json").read_text() == "{}"


def test_the_layout_bench_refuses_bad_sizes_before_anything_runs(monkeypatch, tmp_path, capsys):
    from carx_jax import bench_layout

    monkeypatch.setattr(bench_layout, "run_in_new_process", lambda *a: pytest.fail("ran"))
    with pytest.raises(SystemExit):
        bench.main(["--layout", "--layout-lanes", "0", "--out", str(tmp_path)])
    assert "--layout-lanes: 0 is not an integer >= 1" in capsys.readouterr().err
    for flag in ("--lanes", "--steps", "--rounds"):
        with pytest.raises(SystemExit):
            bench_layout.main([flag, "-2", "--out", str(tmp_path)])
        assert f"{flag}: -2 is not an integer >= 1" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_the_layout_bench_runs_the_agent_with_the_episodes_last_to_the_bit():
    """bench_layout's programs: the belief update and the stationary choice called on arrays with the
    episodes on the trailing axes give the bits of the engine's vmapped layout (and so does the
    episodes-first carry transposed around the update, and the two in one step); the choices are not all
    alike, and the step's predictions are the update's alone (its choices do not feed the update)."""
    import numpy as np

    from carx_jax import bench_layout

    progs = bench_layout.programs(lanes=24, steps=6, seed=3)
    outs = {name: bench_layout._outputs(name, f(*args)) for name, (f, args) in progs.items()}
    for other in ("observe_last", "observe_transposed"):
        for a, b in zip(outs["observe_first"], outs[other]):
            assert a.shape == b.shape and np.array_equal(a, b), other
    for a, b in zip(outs["act_first"], outs["act_last"]):
        assert a.shape == b.shape == (6, 24) and np.array_equal(a, b)
    u = outs["act_first"][0]
    assert np.all(np.abs(u) <= 1.0) and len(np.unique(u)) > 10
    for a, b in zip(outs["step_first"], outs["step_last"]):
        assert a.shape == b.shape == (6, 24) and np.array_equal(a, b)
    assert np.array_equal(outs["step_first"][0], outs["observe_first"][0])
    assert not np.array_equal(outs["step_first"][1], u)  # chosen on the updated beliefs
    # the fast peer's filter: the same predictions, controls and J within round-off
    for a, b in zip(outs["step_first"], outs["step_inverse"]):
        assert a.shape == b.shape and np.allclose(a, b, rtol=1e-12, atol=0)
    assert np.array_equal(outs["step_first"][1], outs["step_inverse"][1])
    r = bench_layout.measure(lanes=8, steps=3, rounds=1, whole_steps=False)
    assert all(r["same_bits_as_episodes_first"].values()) and len(r["same_bits_as_episodes_first"]) == 4
    assert all(v > 0 for v in r["ns_per_lane_step"].values()) and set(r["speedup_episodes_last"]) == {
        "observe", "observe_transposed", "act", "step", "step_inverse_over_first"}
    assert r["inverse_against_first"]["controls_differ"] == 0
    assert "peer_fast" not in r and "engine" not in r


def test_the_layout_bench_times_the_fast_peer_on_its_core():
    """The peer's row: its coupled episodes whole, one Numba thread, ns per agent step from the best call."""
    numba = pytest.importorskip("numba")
    from carx_jax import bench_layout

    threads = numba.get_num_threads()
    row = bench_layout.peer_on_this_core(episodes=3, steps=4, rounds=2)
    assert numba.get_num_threads() == threads  # the one-thread setting is undone
    assert row["episodes"] == 3 and row["threads"] == 1
    assert row["ns_per_agent_step"] == pytest.approx(row["best_s"] / (3 * 4 * 2) * 1e9)
    row = bench_layout.engine_on_this_core(episodes=3, steps=4, rounds=1)
    assert row["episodes"] == 3 and row["ns_per_agent_step"] == pytest.approx(row["best_s"] / (3 * 4 * 2) * 1e9)
