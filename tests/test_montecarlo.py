"""Monte Carlo engine: chunk invariance, resume, folder checks, summaries, sharding."""

import dataclasses
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import carx_jax
from carx_jax import episode
from carx_jax import montecarlo as mc
from carx_jax.engine import plan as engine_plan
from carx_jax.engine import runfolder
from carx_jax.types import Trajectory

STEPS = 30
BASE = carx_jax.ExperimentConfig(episodes=45, steps=STEPS)
BASE = dataclasses.replace(
    BASE,
    agent=dataclasses.replace(BASE.agent, grid_search="stationary"),
    mc=dataclasses.replace(BASE.mc, chunk_size=16, keep_trajectories=45, progress="off"),
)


def with_mc(cfg, **kw):
    return dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, **kw))


def assert_identical(a, b):
    assert a.keys() == b.keys()
    for c in a:
        for k in a[c].summaries:
            np.testing.assert_array_equal(a[c].summaries[k], b[c].summaries[k], err_msg=f"{c} {k}")
        for f in a[c].per_step:
            for k in ("s1", "s2", "n"):
                np.testing.assert_array_equal(a[c].per_step[f][k], b[c].per_step[f][k], err_msg=f"{c} {f} {k}")
        for f in Trajectory._fields:
            np.testing.assert_array_equal(getattr(a[c].kept, f), getattr(b[c].kept, f))


@pytest.fixture(scope="module")
def reference():
    return mc.run(BASE)


def test_results_are_bit_identical_for_any_chunk_size(reference):
    for size in (1, 7, 45, 100):
        assert_identical(reference, mc.run(with_mc(BASE, chunk_size=size)))


def test_chunked_run_equals_one_rollout(reference):
    """The chunked engine gives the rollout's numbers, and its summaries follow from them."""
    for cond in BASE.condition_names:
        traj = carx_jax.simulate(BASE.with_condition(cond))
        kept = reference[cond].kept
        for f in Trajectory._fields:
            np.testing.assert_array_equal(getattr(kept, f), np.asarray(getattr(traj, f)))
        s = reference[cond].summaries
        z, u, y = np.asarray(traj.z), np.asarray(traj.u), np.asarray(traj.y)
        goal = np.asarray(BASE.agent.goal_mean)
        np.testing.assert_allclose(s["mean_surprise"], np.asarray(traj.surprise).mean(axis=1), rtol=1e-13)
        np.testing.assert_allclose(s["mean_goal_nll"], np.asarray(traj.goal_nll).mean(axis=1), rtol=1e-13)
        np.testing.assert_array_equal(s["final_position"], z[:, -1])
        np.testing.assert_array_equal(s["final_control"], u[:, -1])
        np.testing.assert_allclose(s["final_error"], np.abs(z[:, -1] - goal), rtol=1e-15)
        inside = np.abs(y - goal) < BASE.stats.settle_tol
        for e in range(BASE.episodes):
            for i in range(2):
                bad = np.flatnonzero(~inside[e, :, i])
                want = 1 if bad.size == 0 else (bad[-1] + 2 if bad[-1] + 1 < STEPS else -1)
                assert s["settle_step"][e, i] == want
        ps = reference[cond].per_step
        np.testing.assert_allclose(ps["position"]["s1"], z.sum(axis=0), rtol=1e-12)
        np.testing.assert_allclose(ps["control"]["s2"], (u * u).sum(axis=0), rtol=1e-12)
        # and exactly the sequential sums over episodes, in episode order (the chunk-invariant order)
        np.testing.assert_array_equal(ps["position"]["s1"], _sequential(z))
        np.testing.assert_array_equal(ps["control"]["s2"], _sequential(u * u))
        np.testing.assert_array_equal(s["mean_goal_nll"], _sequential(np.moveaxis(traj.goal_nll, 1, 0)) * (1.0 / STEPS))
        np.testing.assert_array_equal(ps["surprise"]["n"], np.full(STEPS, BASE.episodes))


def _sequential(x):
    """0 + x[0] + x[1] + ... one element after the other (the engine's order)."""
    acc = np.zeros_like(x[0])
    for row in x:
        acc = acc + row
    return acc


@pytest.mark.slow
def test_summaries_and_step_sums_are_sequential_sums_to_the_bit():
    """Tallied in the scan and summed on the host, the numbers are the plain sequential
    sums of the trajectories, diverged episodes included (values kept, excluded from the sums)."""
    # unstable plant, loud sensor: some of the 45 episodes blow up, some do not (6 finite, seen)
    plant = dataclasses.replace(BASE.plant, damping=(-1.2, -1.2), dt=0.05, obs_noise_var=1.0)
    cfg = dataclasses.replace(BASE, steps=60, plant=plant, conditions=("coupled",))
    r = mc.run(with_mc(cfg, chunk_size=45))["coupled"]  # one chunk: 45 episodes folded at once on the device
    traj = carx_jax.simulate(cfg.with_condition("coupled"))
    noise = episode.episode_noise(cfg.seed, np.arange(cfg.episodes), cfg.steps, 2)
    fields = episode.rollout_condition(cfg, "coupled", noise)  # every recorded field, the EFE among them
    finite = np.array([all(np.isfinite(v[e]).all() for v in fields.values()) for e in range(cfg.episodes)])
    assert 0 < finite.sum() < cfg.episodes  # both kinds present
    np.testing.assert_array_equal(r.summaries["finite"], finite)
    s, z, u = np.asarray(traj.surprise), np.asarray(traj.z), np.asarray(traj.u)
    per_step = 1.0 / cfg.steps
    np.testing.assert_array_equal(r.summaries["mean_surprise"], _sequential(np.moveaxis(s, 1, 0)) * per_step)
    np.testing.assert_array_equal(r.summaries["final_position"], z[:, -1])  # non-finite where diverged
    np.testing.assert_array_equal(r.summaries["final_control"], u[:, -1])
    ps = r.per_step
    np.testing.assert_array_equal(ps["position"]["s1"], _sequential(np.where(finite[:, None, None], z, 0.0)))
    np.testing.assert_array_equal(ps["control"]["s2"], _sequential(np.where(finite[:, None, None], u * u, 0.0)))
    np.testing.assert_array_equal(ps["position"]["n"], np.full(cfg.steps, finite.sum()))


def test_chunk_noise_program_draws_episode_noise_to_the_bit():
    """The chunk's noise program (compiled on its own) gives the same draws as
    ``episode.episode_noise``, time-major."""
    plan = engine_plan.make_plan([with_mc(BASE, shard=False)], vectorize=False)
    prog = engine_plan.compile_plan(plan, engine_plan.device_acc(plan, [[plan.empty_acc(g) for g in plan.groups]]))
    ids = np.arange(100, 116)
    got = np.asarray(prog.noise(jnp.uint32(7), jnp.asarray(ids, jnp.uint32)).obs)
    want = np.asarray(episode.episode_noise(7, ids, STEPS, 2))
    np.testing.assert_array_equal(got, np.moveaxis(want, 1, 0))


@pytest.mark.slow
def test_only_the_first_episodes_keep_trajectories():
    r = mc.run(with_mc(BASE, keep_trajectories=3))
    assert r["coupled"].kept.y.shape == (3, STEPS, 2)
    assert r["coupled"].summaries["mean_surprise"].shape == (45, 2)


class Interrupt(Exception):
    pass


def test_resume_after_interrupt_gives_the_uninterrupted_numbers(tmp_path, reference, monkeypatch):
    real_update = mc.Progress.update
    calls = {"n": 0}

    def failing_update(self, n, label):
        calls["n"] += 1
        if calls["n"] == 2:  # after the second chunk has been written
            raise Interrupt
        real_update(self, n, label)

    monkeypatch.setattr(mc.Progress, "update", failing_update)
    with pytest.raises(Interrupt):
        mc.run(BASE, run_dir=tmp_path)
    monkeypatch.setattr(mc.Progress, "update", real_update)
    chunks = sorted(p.name for p in (tmp_path / "chunks").iterdir())
    assert chunks == ["chunk_000000.npz", "chunk_000001.npz"]
    loaded = []
    monkeypatch.setattr(runfolder, "load_chunk", lambda path, f=runfolder.load_chunk: loaded.append(path.name) or f(path))
    assert_identical(reference, mc.run(BASE, run_dir=tmp_path))
    assert loaded == chunks  # continued from the saved chunks instead of starting over
    assert len(list((tmp_path / "chunks").iterdir())) == 3


def test_corrupt_chunk_is_run_again(tmp_path, reference):
    mc.run(BASE, run_dir=tmp_path)
    (tmp_path / "chunks" / "chunk_000001.npz").write_bytes(b"not an npz")
    assert_identical(reference, mc.run(BASE, run_dir=tmp_path))


def test_folder_with_another_config_is_refused(tmp_path):
    small = dataclasses.replace(BASE, episodes=20)
    mc.run(small, run_dir=tmp_path)
    before = sorted(p.read_bytes() for p in (tmp_path / "chunks").iterdir())
    other = dataclasses.replace(small, agent=dataclasses.replace(small.agent, eta=0.5))
    with pytest.raises(mc.RunFolderError, match=r"agent\.eta \(folder: 0\.001, now: 0\.5\)"):
        mc.run(other, run_dir=tmp_path)
    assert sorted(p.read_bytes() for p in (tmp_path / "chunks").iterdir()) == before  # untouched
    # settings that change no number (progress display, output) may differ
    mc.run(with_mc(small, progress="log"), run_dir=tmp_path)


@pytest.mark.slow
def _folder_bytes(run_dir):
    """Every file's bytes but the lock's (each run rewrites the lock with its time)."""
    return {p.relative_to(run_dir).as_posix(): p.read_bytes() for p in sorted(run_dir.rglob("*"))
            if p.is_file() and p.name != ".carx-jax.lock"}


def _refused_untouched(run_dir, cfg, monkeypatch, match):
    """mc.run(cfg) on run_dir is refused with a message matching ``match``, nothing compiled and every
    file (but the lock) byte-identical."""
    before = _folder_bytes(run_dir)
    compiled = []
    monkeypatch.setattr(mc, "compile_plan", lambda *a, **k: compiled.append(a))
    with pytest.raises(mc.RunFolderError, match=match):
        mc.run(cfg, run_dir=run_dir)
    assert not compiled and _folder_bytes(run_dir) == before


def test_chunks_of_other_engine_code_are_refused_before_anything_is_written(tmp_path, monkeypatch):
    """A chunk records the digest of the package's code; after an edit of the code (same version),
    resuming refuses the folder, naming the chunk and what to do, and leaves every file as it was."""
    small = dataclasses.replace(BASE, episodes=20)
    mc.run(small, run_dir=tmp_path)
    with np.load(tmp_path / "chunks" / "chunk_000000.npz") as data:
        assert str(data[runfolder.SOURCE_KEY]) == runfolder.engine_source()
    monkeypatch.setattr(runfolder, "engine_source", lambda: "f" * 64)
    _refused_untouched(tmp_path, small, monkeypatch, r"chunk_000000\.npz was computed by engine code [0-9a-f]{12}, "
                       r"and the engine's code is now ffffffffffff .*Delete .*chunks to run the folder afresh")


def test_chunks_of_other_jax_versions_are_refused(tmp_path, monkeypatch):
    small = dataclasses.replace(BASE, episodes=20)
    mc.run(small, run_dir=tmp_path)
    with np.load(tmp_path / "chunks" / "chunk_000001.npz") as data:
        assert str(data[runfolder.RUNTIME_KEY]) == runfolder.engine_runtime()
    import jax
    import jaxlib

    assert runfolder.engine_runtime() == f"jax {jax.__version__}, jaxlib {jaxlib.__version__}"
    monkeypatch.setattr(runfolder, "engine_runtime", lambda: "jax 9.9.9, jaxlib 9.9.9")
    with pytest.raises(mc.RunFolderError, match=rf"chunk_000000\.npz was computed with jax {jax.__version__}, "
                       r"jaxlib .*, and this process has jax 9\.9\.9, jaxlib 9\.9\.9; refusing to mix"):
        runfolder.check(tmp_path, small)


def test_chunks_of_another_device_are_refused(tmp_path, monkeypatch):
    """The device's platform and kind are recorded, and a folder of another device is refused before
    anything is written; a folder without chunks is checked without asking for the device."""
    import jax

    small = dataclasses.replace(BASE, episodes=20)
    mc.run(small, run_dir=tmp_path)
    dev = jax.local_devices()[0]
    with np.load(tmp_path / "chunks" / "chunk_000001.npz") as data:
        assert str(data[runfolder.PLATFORM_KEY]) == runfolder.engine_platform() == f"{dev.platform} ({dev.device_kind})"
    runfolder.check(tmp_path, small)  # the same device: accepted
    monkeypatch.setattr(runfolder, "engine_platform", lambda: "gpu (NVIDIA H100 80GB HBM3)")
    _refused_untouched(tmp_path, small, monkeypatch, rf"chunk_000000\.npz was computed on {dev.platform} .*, and "
                       r"this process runs on gpu \(NVIDIA H100 80GB HBM3\); refusing to mix")
    monkeypatch.setattr(runfolder, "engine_platform", lambda: pytest.fail("the device was asked for"))
    runfolder.check(tmp_path / "new", small)


def test_chunks_that_record_no_engine_code_are_refused(tmp_path):
    small = dataclasses.replace(BASE, episodes=20)
    mc.run(small, run_dir=tmp_path)
    path = tmp_path / "chunks" / "chunk_000001.npz"
    with np.load(path) as data:
        old = {k: data[k] for k in data.files if k != runfolder.SOURCE_KEY}
    np.savez(path, **old)  # as an engine before the digest wrote it
    with pytest.raises(mc.RunFolderError, match=r"chunk_000001\.npz was computed by an engine that did not record"):
        runfolder.check(tmp_path, small)


def test_a_whole_folder_list_is_checked_before_any_folder_is_claimed(tmp_path, monkeypatch):
    small = dataclasses.replace(BASE, episodes=20)
    mc.run(small, run_dir=tmp_path / "old")
    monkeypatch.setattr(runfolder, "engine_source", lambda: "0" * 64)
    with pytest.raises(mc.RunFolderError, match="old/chunks/chunk_000000"):
        mc.run_jobs([small, small], [tmp_path / "new", tmp_path / "old"], vectorize=False)
    assert not (tmp_path / "new" / "mc_config.json").exists()  # the first folder was not claimed


def test_the_engine_digest_follows_the_package_files():
    import hashlib
    import pathlib

    root = pathlib.Path(carx_jax.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    assert runfolder.engine_source() == digest.hexdigest()
    assert len(list(root.rglob("*.py"))) > 50  # the whole package, subpackages included


def test_diverged_episodes_are_flagged_and_excluded():
    """Negative damping makes the plant unstable; its episodes go non-finite."""
    cfg = dataclasses.replace(
        BASE,
        steps=60,
        plant=dataclasses.replace(BASE.plant, damping=(-3.0, -3.0), dt=0.05),
        conditions=("coupled",),
    )
    r = mc.run(cfg)["coupled"]
    finite = r.summaries["finite"]
    assert (~finite).sum() > 0
    assert np.all(r.per_step["surprise"]["n"] <= finite.sum())
    from carx_jax import stats

    summary = stats.summarize({"coupled": (r.summaries, r.per_step)})
    assert summary.conditions["coupled"].diverged == int((~finite).sum())
    json.dumps(summary.to_json(), allow_nan=False)  # no NaN leaks into the summary


def test_progress_bar_and_log_lines(caplog):
    import io
    import logging

    stream = io.StringIO()
    p = mc.Progress(100, "bar", stream=stream)
    p.update(40, "x")
    p.update(60, "x")
    assert "100/100 episodes" in stream.getvalue() and stream.getvalue().endswith("\n")
    with caplog.at_level(logging.INFO, logger="carx_jax.montecarlo"):
        q = mc.Progress(10, "log", every_s=1e9)
        q.update(5, "y")
        q.update(5, "y")
    assert [r.getMessage().split(",")[0] for r in caplog.records] == ["y: 10/10 episodes"]



def test_progress_rate_counts_the_chunks_after_the_compiling_one(caplog):
    """The first chunk (100 s with compilation) is not counted in the rate that follows it: two
    more chunks of 10 episodes in 1 s each give 10 episodes/s and 1 s per 10 episodes left."""
    import logging

    clock = iter([0.0, 100.0, 100.0, 101.0, 102.0]).__next__
    with caplog.at_level(logging.INFO, logger="carx_jax.montecarlo"):
        p = mc.Progress(40, "log", every_s=0.0, clock=clock)  # t = 0
        p.update(10, "z")  # t = 100: the first chunk, compilation included
        p.start_rate()  # t = 100
        p.update(10, "z")  # t = 101
        p.update(10, "z")  # t = 102
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "z: 10/40 episodes, 0 episodes/s (so far, compilation included), 300.0 s left"
    assert lines[1:] == ["z: 20/40 episodes, 10 episodes/s, 2.0 s left", "z: 30/40 episodes, 10 episodes/s, 1.0 s left"]

@pytest.mark.slow
def test_sharded_over_two_host_devices_gives_the_same_numbers(tmp_path):
    code = (
        "import dataclasses, jax, numpy as np, carx_jax; from carx_jax import montecarlo as mc\n"
        "assert jax.local_device_count() == int(%r)\n"
        "cfg = carx_jax.ExperimentConfig(episodes=45, steps=30)\n"
        "cfg = dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, grid_search='stationary'),"
        " mc=dataclasses.replace(cfg.mc, chunk_size=16, keep_trajectories=45, progress='off'))\n"
        "r = mc.run(cfg)\n"
        "np.savez(%r, **{f'{c}_{k}': v for c, x in r.items() for k, v in x.summaries.items()},"
        " **{f'{c}_u': x.kept.u for c, x in r.items()})\n"
    )
    out = {}
    for n in (1, 2):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={n}", "JAX_PLATFORMS": "cpu"}
        path = str(tmp_path / f"dev{n}.npz")
        res = subprocess.run([sys.executable, "-c", code % (str(n), path)], env=env, capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        out[n] = np.load(path)
    assert sorted(out[1].files) == sorted(out[2].files)
    for k in out[1].files:
        np.testing.assert_array_equal(out[1][k], out[2][k], err_msg=k)


@pytest.mark.slow
def test_vectorized_sweep_gives_the_one_run_per_value_numbers():
    values = [(1e-5, 1.0, 1e-3, "verlet"), (1e-3, 2.0, 1e-2, "verlet"), (1e-7, 0.5, 0.0, "verlet")]
    cfgs = [
        dataclasses.replace(
            BASE,
            plant=dataclasses.replace(BASE.plant, obs_noise_var=v, mass=(m, 1.0), integrator=i),
            agent=dataclasses.replace(BASE.agent, eta=e),
        )
        for v, m, e, i in values
    ]
    vec = mc.run_jobs(cfgs)
    for k, cfg in enumerate(cfgs):
        assert_identical(vec[k], mc.run(cfg))
    # the values really differ between jobs
    assert not np.array_equal(vec[0]["coupled"].summaries["mean_surprise"], vec[1]["coupled"].summaries["mean_surprise"])


def test_vectorized_sweep_refuses_values_that_change_the_compiled_function():
    cfgs = [BASE, dataclasses.replace(BASE, agent=dataclasses.replace(BASE.agent, n_grid=101))]
    with pytest.raises(ValueError, match=r"job 1 differs from job 0 in agent\.n_grid"):
        mc.run_jobs(cfgs)
