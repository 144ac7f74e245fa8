"""Reliability, tried as a hostile user would: kills, two writers, failed writes, divergence,
long horizons and byte-for-byte reproducibility (docs/reliability.md).

The CLI tests run the real ``carx-jax`` command in subprocesses; they share one persistent
compilation cache (in a temporary folder) so that only the first run of a shape compiles.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import carx_jax
from carx_jax import controllers, episode, experiment, io, montecarlo, plants
from carx_jax.controllers import arx_efe
from carx_jax.config import ExperimentConfig
from carx_jax.types import Trajectory

RESULT_FILES = ("summary.json", "summary.md", "trajectories.npz", "episodes.npz")
# long enough (about 190 chunks) that a signal sent after the third chunk file lands mid-run
LONG = ["episodes=3000", "steps=30", "mc.chunk_size=16", "mc.keep_trajectories=4", "output.figures=false"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("xla-cache"))


def cli_args(run_dir, args, cache):
    return [sys.executable, "-m", "carx_jax.cli", *args, f"mc.compile_cache={cache}", f"hydra.run.dir={run_dir}"]


def run_cli(run_dir, args, cache, env=None, timeout=600):
    cwd = next(p for p in run_dir.parents if p.is_dir())
    return subprocess.run(cli_args(run_dir, args, cache), capture_output=True, text=True, timeout=timeout,
                          env=env, cwd=str(cwd))


def strict_json(path):
    """json.loads that refuses NaN and Infinity (which json.dumps(allow_nan=False) never writes)."""

    def bad(token):
        raise AssertionError(f"{path}: non-finite number {token}")

    return json.loads(path.read_text(), parse_constant=bad)


def chunk_files(run_dir):
    return sorted((run_dir / "chunks").glob("chunk_*.npz")) if (run_dir / "chunks").is_dir() else []


def wait_for_chunks(proc, run_dir, count, timeout=300):
    t0 = time.monotonic()
    while len(chunk_files(run_dir)) < count:
        assert proc.poll() is None, f"the run ended before {count} chunk files: {proc.communicate()}"
        assert time.monotonic() - t0 < timeout, "no chunk files appeared"
        time.sleep(0.005)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache):
    """An uninterrupted run of LONG: its result files' bytes."""
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    res = run_cli(run_dir, LONG, cache)
    assert res.returncode == 0, res.stderr
    return {name: (run_dir / name).read_bytes() for name in RESULT_FILES}


# --------------------------------------------------------------------------- kills and resume


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["SIGINT", "SIGTERM", "SIGKILL"])
def test_killed_run_leaves_complete_chunks_and_resumes_to_the_same_bytes(tmp_path, cache, reference, sig):
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(cli_args(run_dir, LONG, cache), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=str(tmp_path))
    wait_for_chunks(proc, run_dir, 3)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    total = math.ceil(3000 / 16)
    saved = chunk_files(run_dir)
    assert 3 <= len(saved) < total, "the signal did not land mid-run"
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
    else:  # a clean stop: one line saying how to continue, no traceback, exit 130
        assert proc.returncode == 130, err
        assert "interrupted" in err and "Traceback" not in err
        assert not list((run_dir / "chunks").glob(".*.tmp")), "a clean stop leaves no partial file"
    assert not (run_dir / "summary.json").exists()
    for i, path in enumerate(saved):  # every chunk file on disk is complete and readable, in order
        with np.load(path) as data:
            lo, hi = (int(v) for v in data["episodes"])
            assert (lo, hi) == (16 * i, 16 * (i + 1)), path
            for c in ("coupled", "uncoupled"):
                assert data[f"{c}/mean_surprise"].shape == (16, 2) and data[f"{c}/finite"].all(), path
    again = run_cli(run_dir, LONG, cache)
    assert again.returncode == 0, again.stderr
    assert f"loaded {len(saved)} of {total} chunks" in again.stdout  # Hydra logs to stdout
    for name in RESULT_FILES:
        assert (run_dir / name).read_bytes() == reference[name], name
    assert not list(run_dir.rglob(".*.tmp"))


# --------------------------------------------------------------------------- two writers


def test_signals_stop_a_block_only_where_it_checks(capfd):
    """A signal handler that raises lands anywhere, C code included (CI once saw SIGTERM turn
    into a SystemError inside NumPy's dtype lookup); the first signal must only be recorded."""
    try:
        before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        with io.stop_at_safe_points():
            io.check_stop()  # nothing asked yet: no-op
            with io.stop_at_safe_points():  # a nested block is part of the outer one: its end raises nothing
                os.kill(os.getpid(), signal.SIGTERM)  # the handler runs as soon as this returns
                for _ in range(1000):  # and the conversion that once failed goes on undisturbed
                    jnp.asarray(np.arange(3), jnp.uint32)
            with pytest.raises(KeyboardInterrupt, match="signal 15"):
                io.check_stop()
            io.check_stop()  # delivered once
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            with pytest.raises(KeyboardInterrupt, match="signal 2"):  # asked twice: at once
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5)
        assert "stopping after the chunk in progress" in capfd.readouterr().err
        assert {s: signal.getsignal(s) for s in before} == before, "the previous handlers are back"

        with pytest.raises(KeyboardInterrupt, match="signal 15"):  # asked after the last check: at the end
            with io.stop_at_safe_points():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.01)
        io.check_stop()  # outside any block: no-op
    except KeyboardInterrupt as err:  # a failure of this test, not an interrupt of the whole session
        pytest.fail(f"a signal raised where no check was: {err!r}")


@pytest.mark.slow
def test_a_second_process_on_a_busy_folder_is_refused(tmp_path, cache, reference):
    run_dir = tmp_path / "run"
    slow = [*LONG, "mc.chunk_size=1"]  # 3000 chunk files: the first run is still busy when the second starts
    first = subprocess.Popen(cli_args(run_dir, slow, cache), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=str(tmp_path))
    wait_for_chunks(first, run_dir, 2)
    hydra_before = {p.name: p.read_bytes() for p in (run_dir / ".hydra").iterdir()}
    second = run_cli(run_dir, slow, cache)
    assert first.poll() is None, "the first run ended before the second one tried"
    lines = second.stderr.strip().splitlines()
    assert second.returncode == 2 and len(lines) == 1, second.stderr
    assert "in use by another carx-jax run" in lines[0] and f"pid {first.pid}" in lines[0]
    assert {p.name: p.read_bytes() for p in (run_dir / ".hydra").iterdir()} == hydra_before
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    for name in RESULT_FILES:  # the first run was not disturbed (and the chunk size changes no byte)
        assert (run_dir / name).read_bytes() == reference[name], name


@pytest.mark.slow
def test_folder_lock_is_exclusive_across_processes_and_dies_with_its_holder(tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from carx_jax import io\n"
         f"with io.folder_lock({str(tmp_path)!r}):\n    print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    assert f"pid {holder.pid}" in io.folder_holder(tmp_path)
    with pytest.raises(io.FolderBusyError, match="in use by another carx-jax run"):
        with io.folder_lock(tmp_path):
            pass
    holder.kill()  # even kill -9 releases it
    holder.wait()
    assert io.folder_holder(tmp_path) is None
    with io.folder_lock(tmp_path), io.folder_lock(tmp_path):  # re-entrant within a process
        assert io.folder_holder(tmp_path) is None  # our own lock does not count as busy


# --------------------------------------------------------------------------- failed writes


def small_cfg(**kw):
    cfg = ExperimentConfig(episodes=16, steps=12)
    return dataclasses.replace(
        cfg, mc=dataclasses.replace(cfg.mc, chunk_size=8, keep_trajectories=2, progress="off", compile_cache="off"),
        output=dataclasses.replace(cfg.output, figures=False), **kw)


def test_a_failed_write_raises_a_clear_error_and_keeps_earlier_results(tmp_path, monkeypatch):
    cfg = small_cfg()
    experiment.run(cfg, tmp_path)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    real_replace = os.replace

    def full_disk(src, dst):
        if str(dst).endswith("summary.json"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(io.os, "replace", full_disk)
    with pytest.raises(io.WriteError, match=r"cannot write .*summary\.json: No space left on device; an earlier"):
        experiment.run(cfg, tmp_path)
    monkeypatch.undo()
    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    changing = ("run_info.json", io.LOCK_NAME)  # timings; the lock holder's pid and time
    assert {p: b for p, b in after.items() if p.name not in changing} == {
        p: b for p, b in before.items() if p.name not in changing}
    assert not list(tmp_path.rglob(".*.tmp"))


@pytest.mark.slow
def test_cli_unwritable_places_give_one_clear_line(tmp_path, cache):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    res = run_cli(blocker / "run", ["episodes=8", "steps=5"], cache)
    assert res.returncode == 2 and res.stderr.strip().count("\n") == 0, res.stderr
    assert "cannot create the output folder" in res.stderr and "Not a directory" in res.stderr
    # a result file that cannot be replaced (here: a folder in its place) after the run
    run_dir = tmp_path / "run"
    (run_dir / "summary.json").mkdir(parents=True)
    res = run_cli(run_dir, ["episodes=8", "steps=5", "output.figures=false"], cache)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "cannot write" in res.stderr and "summary.json" in res.stderr
    assert len(chunk_files(run_dir)) == 1  # the completed chunk is kept: a rerun after the fix resumes


# --------------------------------------------------------------------------- reproducibility


@pytest.mark.slow
def test_same_command_gives_identical_bytes_across_processes_chunk_sizes_and_device_counts(tmp_path, cache):
    args = ["episodes=40", "steps=20", "mc.keep_trajectories=40", "output.figures=false"]
    variants = {
        "first": ([], {}),
        "second process": ([], {}),
        "chunk 7": (["mc.chunk_size=7"], {}),
        "chunk 1": (["mc.chunk_size=1"], {}),
        "1 device": ([], {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}),
        "3 devices, chunk 5": (["mc.chunk_size=5"], {"XLA_FLAGS": "--xla_force_host_platform_device_count=3"}),
    }
    files = {}
    for name, (extra, env) in variants.items():
        run_dir = tmp_path / name.replace(" ", "_").replace(",", "")
        res = run_cli(run_dir, args + extra, cache, env={**os.environ, **env})
        assert res.returncode == 0, (name, res.stderr)
        info = strict_json(run_dir / "run_info.json")
        if env:
            n = int(env["XLA_FLAGS"].rsplit("=", 1)[1])
            assert len(info["environment"]["devices"]) == n, name
        files[name] = {f: (run_dir / f).read_bytes() for f in ("summary.json", "trajectories.npz", "episodes.npz")}
    for name, got in files.items():
        for f, data in got.items():
            assert data == files["first"][f], (name, f)


@pytest.mark.slow
def test_run_folder_records_what_is_needed_to_repeat_it(tmp_path, cache):
    run_dir = tmp_path / "run"
    res = run_cli(run_dir, ["episodes=8", "steps=5", "output.figures=false", "agent.eta=0.5"], cache)
    assert res.returncode == 0, res.stderr
    env = strict_json(run_dir / "run_info.json")["environment"]
    for key in ("carx_jax", "git_commit", "jax", "jaxlib", "numpy", "python", "devices", "x64"):
        assert key in env, key
    assert env["carx_jax"] == carx_jax.__version__ and env["jax"] == jax.__version__ and env["x64"] is True
    assert env["numpy"] == np.__version__ and env["devices"]
    summary = strict_json(run_dir / "summary.json")
    assert summary["config"]["agent"]["eta"] == 0.5 and summary["config"]["seed"] == 0
    assert "agent.eta=0.5" in (run_dir / ".hydra" / "overrides.yaml").read_text()
    assert (run_dir / ".hydra" / "config.yaml").is_file()


# --------------------------------------------------------------------------- divergence


@pytest.mark.slow
def test_diverging_episodes_are_counted_and_excluded_through_the_cli(tmp_path, cache):
    # negative damping (and a loud sensor): the plant is unstable and most, not all, episodes blow up
    run_dir = tmp_path / "run"
    args = ["episodes=64", "steps=60", "plant.damping=[-1.2,-1.2]", "plant.dt=0.05", "plant.obs_noise_var=1.0",
            "output.figures=true", "mc.keep_trajectories=4", "output.figure_episode=0"]
    res = run_cli(run_dir, args, cache)
    assert res.returncode == 0, res.stderr
    summary = strict_json(run_dir / "summary.json")  # no NaN or Infinity anywhere
    eps = np.load(run_dir / "episodes.npz")
    finite = {c: eps[f"{c}/finite"] for c in ("coupled", "uncoupled")}
    for c, ok in finite.items():
        cond = summary["conditions"][c]
        assert cond["diverged"] == int((~ok).sum())
        assert 0 < cond["diverged"] < 64, "the setting should make some, not all, episodes diverge"
        for a, agent in enumerate(cond["agents"]):
            vals = eps[f"{c}/mean_surprise"][:, a]
            assert agent["mean_surprise"]["n"] == ok.sum()
            assert agent["mean_surprise"]["mean"] == pytest.approx(float(vals[ok].mean()), rel=1e-12)
        means = np.asarray(cond["per_step"]["surprise"]["mean"], dtype=float)  # (steps, agents), finite episodes
        assert means.shape == (60, 2) and np.all(np.isfinite(means))
    both = finite["coupled"] & finite["uncoupled"]
    (pair,) = summary["paired"]
    assert (pair["first"], pair["second"]) == ("coupled", "uncoupled")
    for agent in pair["agents"]:
        assert agent["mean_surprise"]["n"] == both.sum()
    assert "diverged" in (run_dir / "summary.md").read_text()


# --------------------------------------------------------------------------- long horizons


def final_beliefs(cfg, n_episodes=8):
    """The beliefs after the last step of ``n_episodes`` episodes (the engine's own step function)."""
    plant = plants.build(cfg.plant, jnp.float64)
    ctrl = controllers.build("arx_efe", cfg.agent, cfg.context())
    fns = episode.episode_functions(plant, ctrl)
    goal = episode.goal_of(cfg, jnp.float64)
    noise = episode.episode_noise(cfg.seed, np.arange(n_episodes), cfg.steps, cfg.n_agents, cfg.dtype)

    def one(noise_e):
        pp, cp = plant.params, ctrl.params
        carry = fns.start(pp, cp, noise_e[0])
        carry, _, steps = episode.scan_steps(fns, pp, fns.prepare(pp), cp, goal, carry, noise_e[1:], None, None)
        return carry.ctrl.beliefs, steps

    beliefs, steps = jax.jit(jax.vmap(one))(noise)
    return beliefs, Trajectory(y=steps.y, u=steps.u, z=steps.z, pred_mean=steps.info.pred_mean,
                               pred_var=steps.info.pred_var, surprise=steps.info.surprise, goal_nll=steps.goal_nll)


@pytest.mark.slow
@pytest.mark.parametrize("coupled", [True, False], ids=["coupled", "uncoupled"])
def test_ten_thousand_steps_keep_the_precision_spd_and_beta_positive(coupled):
    cfg = ExperimentConfig(episodes=8, steps=10_000).with_condition("coupled" if coupled else "uncoupled")
    beliefs, traj = final_beliefs(cfg)
    chol = np.asarray(beliefs.chol)  # (episodes, agents, D, D)
    assert np.all(np.isfinite(chol)) and np.all(np.triu(chol, 1) == 0)
    assert np.all(np.diagonal(chol, axis1=-2, axis2=-1) > 0)
    lam = chol @ np.swapaxes(chol, -1, -2)
    eig = np.linalg.eigvalsh(lam)
    assert np.all(eig > 0), eig.min()
    assert np.all(np.asarray(beliefs.beta) > 0) and np.all(np.isfinite(np.asarray(beliefs.beta)))
    assert np.all(np.asarray(beliefs.alpha) == cfg.agent.alpha0 + 0.5 * cfg.steps)  # exact: halves add exactly
    assert np.all(np.asarray(traj.pred_var) > 0) and np.all(np.isfinite(np.asarray(traj.surprise)))
    if not coupled:  # the other agents' slots kept the prior to the bit, 10 000 updates later
        own = arx_efe.feature_mask(cfg.agent, cfg.n_agents)
        other = ~own[0]
        assert np.all(np.asarray(beliefs.mean)[..., other] == 0)
        d = np.sqrt(cfg.agent.lambda0)
        idx = np.flatnonzero(other)
        assert np.all(chol[..., idx, idx] == d)
        assert np.all(chol[..., idx, :][..., :, ~other] == 0) and np.all(chol[..., :, idx][..., ~other, :] == 0)


@pytest.mark.slow
def test_float32_warning_names_the_horizon(caplog):
    import logging

    cfg = dataclasses.replace(small_cfg(), dtype="float32")
    with caplog.at_level(logging.WARNING, logger="carx_jax.montecarlo"):
        montecarlo.run(cfg)
    text = " ".join(r.getMessage() for r in caplog.records)
    assert "float32" in text and "float64" in text and "docs/reliability.md" in text and "10000 steps" in text
