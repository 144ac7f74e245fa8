"""Chunks are never larger than the episodes they run, and a chunk that cannot fit is refused up front."""

import dataclasses
import os
import subprocess
import sys

import pytest

import carx_jax
from carx_jax.engine import budget, plan as engine_plan

CFG = carx_jax.ExperimentConfig(episodes=20, steps=30)


def with_mc(cfg, **kw):
    return dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, **kw))


def test_a_chunk_is_capped_at_the_episodes_it_runs():
    plan = engine_plan.make_plan([with_mc(CFG, chunk_size=200_000)], vectorize=False)
    mult = 8 * plan.devices
    assert plan.size == 20 and plan.n_chunks == 1
    assert plan.batch == -(-20 // mult) * mult  # rounded up to the batch multiple, not to 200 000
    plan = engine_plan.make_plan([with_mc(dataclasses.replace(CFG, episodes=1000), chunk_size=300)], vectorize=False)
    assert (plan.size, plan.n_chunks) == (300, 4)


def test_the_estimate_covers_what_the_compiled_chunk_needs():
    """XLA's own account of the run program (arguments, outputs, temporaries) is within the estimate."""
    cfg = with_mc(dataclasses.replace(CFG, episodes=512, steps=40), chunk_size=512, shard=False)
    plan = engine_plan.make_plan([cfg], vectorize=False)
    acc = engine_plan.device_acc(plan, [[plan.empty_acc(g) for g in plan.groups]])
    prog = engine_plan.compile_plan(plan, acc)
    stats = prog.runs[0].memory_analysis()
    used = stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes
    device, host = budget.per_episode_bytes(plan.plant.signals, plan.groups, cfg.steps, cfg.dtype)
    estimate = plan.batch * device
    assert used <= estimate <= 4 * used, (used, estimate)
    assert host > 0


def test_a_chunk_that_cannot_fit_is_refused_with_the_estimate_and_the_largest_that_would():
    plan = engine_plan.make_plan([CFG], vectorize=False)
    free = (50 * 2**20, 50 * 2**20, "a small device")  # 50 MiB free
    with pytest.raises(ValueError) as info:
        budget.check_fits(100_000, 0, plan.plant.signals, plan.groups, CFG.steps, CFG.dtype, 100_000, available=free)
    msg = str(info.value)
    assert msg.startswith("mc.chunk_size = 100000: a chunk of 100000 episodes needs about ")
    assert "GiB on the device" in msg and "a small device" in msg
    largest = int(msg.split("the largest chunk that fits is about ")[1].split()[0])
    device, _ = budget.per_episode_bytes(plan.plant.signals, plan.groups, CFG.steps, CFG.dtype)
    assert 0 < largest <= budget.USABLE * free[0] / device < largest + 8  # the largest multiple of 8 that fits
    budget.check_fits(largest, 0, plan.plant.signals, plan.groups, CFG.steps, CFG.dtype, largest, available=free)
    with pytest.raises(ValueError, match=r"not even the smallest chunk \(16 episodes\) fits"):
        budget.check_fits(16, 0, plan.plant.signals, plan.groups, CFG.steps, CFG.dtype, 16,
                          available=(1e5, 1e9, "a tiny device"), n_devices=2)


def test_auto_chunk_is_the_smallest_that_the_conditions_controllers_declare():
    """``mc.chunk_size: auto`` (the default): each controller's own chunk size (cheap ones run faster in
    bigger chunks), the smallest over the run's conditions; an explicit size is taken as it is."""
    from carx_jax import controllers, load_config
    from carx_jax.engine import runfolder

    assert CFG.mc.chunk_size == "auto"
    # the one-step ARX-EFE agents declare 2000, the planning ones (a function of the settings) 1000 up to
    # H = 2 and 250 beyond
    assert controllers.chunk_size("arx_efe") == 2000 and controllers.DEFAULT_CHUNK == 1000
    for horizon, size in ((1, 1000), (2, 1000), (3, 250), (10, 250)):
        planning = load_config(["agent.optimizer=newton", f"agent.horizon={horizon}"])
        assert controllers.chunk_size("arx_efe", planning.settings("coupled")) == size, horizon
        assert planning.chunk_episodes == size, horizon
    assert controllers.chunk_size("lqg") == controllers.chunk_size("pid") == 5000
    big = dataclasses.replace(CFG, episodes=12_000)
    for conditions, size in ((["coupled", "uncoupled"], 2000), (["lqg"], 5000), (["lqg", "zero"], 5000),
                             (["lqg", "coupled"], 2000), (["mpc"], 1000), (["mpc", "coupled"], 1000)):
        cfg = dataclasses.replace(load_config([f"conditions=[{','.join(conditions)}]"]), episodes=12_000, steps=30)
        assert cfg.chunk_episodes == size, conditions
        plan = engine_plan.make_plan([cfg], vectorize=False)
        assert (plan.size, plan.n_chunks) == (size, -(-12_000 // size)), conditions
    assert with_mc(big, chunk_size=300).chunk_episodes == 300
    # a run folder records the size auto chose: chunks of 2000 resume under auto choosing 2000, and no other
    lqg = dataclasses.replace(load_config(["conditions=[lqg]"]), episodes=12_000)
    assert runfolder.fingerprint(big) == runfolder.fingerprint(with_mc(big, chunk_size=2000))
    assert runfolder.fingerprint(big) != runfolder.fingerprint(with_mc(big, chunk_size=1000))
    assert runfolder.fingerprint(lqg)["mc"]["chunk_size"] == 5000
    ran = runfolder.execution_config(lqg)["mc"]
    assert (ran["chunk_size"], ran["chunk_size_setting"]) == (5000, "auto")
    assert "chunk_size_setting" not in runfolder.execution_config(with_mc(lqg, chunk_size=700))["mc"]
    with pytest.raises(ValueError, match=r"register\('x'\): chunk_size must be an integer >= 1, a function of the "
                                         r"settings or None, not 0"):
        controllers.register("x", object, lambda s, c: None, chunk_size=0)
    assert "x" not in controllers.REGISTRY
    controllers.register("x", dict, lambda s, c: None, chunk_size=lambda settings: 0)
    try:
        with pytest.raises(ValueError, match=r"controller 'x': its chunk_size function returned 0, not an integer"):
            controllers.chunk_size("x")
    finally:
        del controllers.REGISTRY["x"]


def _cli(tmp_path, *args, wrap=()):
    env = {**os.environ, "JAX_LOG_COMPILES": "1"}
    return subprocess.run([*wrap, sys.executable, "-m", "carx_jax.cli", f"hydra.run.dir={tmp_path / 'run'}",
                           "mc.compile_cache=off", "output.figures=false", *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_a_huge_chunk_size_with_few_episodes_runs_small(tmp_path):
    """Before the cap, episodes=20 mc.chunk_size=200000 padded the chunk to 200 000 episodes (72 s, 12.9 GB)."""
    # the run's own peak: measured by a parent of its own (this process's RUSAGE_CHILDREN is the largest
    # of every child it ever had, and an earlier test's bigger run would be read as this one's)
    peak = tmp_path / "peak_kib"
    wrap = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[2:]); "
            "open(sys.argv[1], 'w').write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)); "
            "sys.exit(r.returncode)")
    out = _cli(tmp_path, "episodes=20", "mc.chunk_size=200000", wrap=(sys.executable, "-c", wrap, str(peak)))
    assert out.returncode == 0, out.stderr
    peak_mib = int(peak.read_text()) / 1024
    assert 100 < peak_mib < 1500, peak_mib  # a 24-episode chunk, not a 200 000-episode one
    assert (tmp_path / "run" / "summary.json").is_file()


@pytest.mark.slow
def test_a_chunk_beyond_the_memory_is_refused_before_anything_compiles(tmp_path):
    out = _cli(tmp_path, "episodes=100000000", "mc.chunk_size=100000000")
    assert out.returncode == 2, out.stderr
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("carx-jax: error: mc.chunk_size = 100000000: a chunk of "), lines
    assert "the largest chunk that fits is about" in lines[0]
    assert "Compiling" not in out.stdout + out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "run").exists()  # refused before Hydra made the run folder
