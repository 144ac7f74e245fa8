"""A multirun through a real SLURM scheduler (one localhost node) gives the basic launcher's files, to the bit.

The module fixture installs Debian's slurm-wlm and munge when they are missing and starts
munged, slurmctld and slurmd from a temporary folder (tests/slurm_cluster.py; the same set-up by
hand is in docs/scale-out.md). It skips only where it cannot work at all (not root, no
apt-get/dpkg); as root, a cluster that does not come up fails the test with the daemons' logs.
"""

import contextlib
import json
import os
import re
import signal
import subprocess
import sys

import numpy as np
import pytest
from slurm_cluster import ClusterError, SlurmCluster, skip_reason, terminate_as_interrupt

pytestmark = pytest.mark.slow

NOISE = [1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2]  # sweeps/noise.yaml, in job order
COMMON = ["+sweep=noise", "episodes=4", "steps=8", "mc.keep_trajectories=1", "output.figures=false",
          "mc.compile_cache=off", "mc.progress=off"]
# configs/hydra/launcher/slurm.yaml asks for 8 CPUs, one GPU and 32 GB: more than this node has
SLURM_RESOURCES = ["hydra.launcher.gpus_per_node=null", "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=1",
                   "hydra.launcher.tasks_per_node=1", "hydra.launcher.nodes=1", "hydra.launcher.timeout_min=5"]


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    reason = skip_reason()
    if reason is not None:
        pytest.skip(reason)
    cluster = SlurmCluster(tmp_path_factory.mktemp("slurm"))
    # a SIGTERM (a CI time-out, kill) ends the test like Ctrl-C, so that the daemons are still stopped
    sigterm = signal.getsignal(signal.SIGTERM)
    if sigterm == signal.SIG_DFL:
        signal.signal(signal.SIGTERM, terminate_as_interrupt)
    try:
        cluster.start()
    except Exception as err:  # noqa: BLE001 - as root, any set-up problem fails the test (below), never skips it
        kind = "" if isinstance(err, ClusterError) else f"{type(err).__name__}: "
        cluster.failure = f"the single-node SLURM cluster did not start: {kind}{err}\n{cluster.log_tails()}"
    except BaseException:  # e.g. Ctrl-C during the set-up: stop what was started
        with contextlib.suppress(ClusterError):
            cluster.stop()
        signal.signal(signal.SIGTERM, sigterm)
        raise
    try:
        yield cluster
    finally:
        try:
            cluster.stop()  # raises (an error at tear-down) if jobs or stray processes were left
        finally:
            signal.signal(signal.SIGTERM, sigterm)


def run_sweep(tmp_path, name, extra, env, slurm, timeout=180):
    cmd = [sys.executable, "-m", "carx_jax.cli", "-m", *COMMON, *extra, f"hydra.sweep.dir={tmp_path / name}"]
    try:
        return subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as err:
        # Without accounting, sacct cannot tell submitit that SLURM ended a job (time limit, scancel):
        # the launcher would wait for a result file for ever. The time-out makes that a failure.
        stderr = err.stderr.decode(errors="replace") if isinstance(err.stderr, bytes) else err.stderr or ""
        pytest.fail(f"the {name} sweep was still running after {timeout} s (killed):\n{stderr[-4000:]}\n"
                    f"{slurm.log_tails()}", pytrace=False)


def test_slurm_multirun_matches_the_basic_launcher(slurm, tmp_path):
    if slurm.failure:
        pytest.fail(slurm.failure, pytrace=False)
    env = {**os.environ, **slurm.env, "JAX_LOG_COMPILES": "0", "HYDRA_FULL_ERROR": "1"}

    out = run_sweep(tmp_path, "slurm", ["hydra/launcher=slurm", f"hydra.launcher.partition={slurm.partition}",
                                        *SLURM_RESOURCES], env, slurm)
    assert out.returncode == 0, f"{out.stderr[-6000:]}\n{slurm.log_tails()}"
    basic = run_sweep(tmp_path, "basic", [], env, slurm)
    assert basic.returncode == 0, basic.stderr[-6000:]

    # The sweep went through sbatch as one job array, and slurmctld (ours) ran every task to exit status 0.
    assert slurm.wait_for_empty_queue() == []  # nothing left in the queue
    ctld = slurm.controller_log()
    arrays = re.findall(r"_slurm_rpc_submit_batch_job: JobId=(\d+) ", ctld)
    assert len(arrays) == 1, ctld[-3000:]
    array = arrays[0]
    script = (tmp_path / "slurm" / ".submitit" / array / f"{array}_submission.sh").read_text()
    for flag in (f"--array=0-{len(NOISE) - 1}%{len(NOISE)}", f"--partition={slurm.partition}", "--cpus-per-task=1",
                 "--mem=1GB", "--ntasks-per-node=1", "--nodes=1", "--time=5"):
        assert f"#SBATCH {flag}\n" in script, (flag, script)
    assert "--gpus-per-node" not in script, script
    for k in range(len(NOISE)):
        task = f"{array}_{k}"
        # started by the main scheduler ("sched: Allocate ... #CPUs=1") or, when it gets there first, by the
        # backfill scheduler ("sched/backfill: _start_job: Started ... in PARTITION on NODE"): which one is timing
        main = rf"sched: Allocate JobId={task}\(\d+\) NodeList={slurm.node} #CPUs=1 Partition={slurm.partition}"
        backfill = rf"sched/backfill: _start_job: Started JobId={task}\(\d+\) in {slurm.partition} on {slurm.node}"
        assert re.search(main, ctld) or re.search(backfill, ctld), (task, ctld[-3000:])
        assert re.search(rf"_job_complete: JobId={task}\(\d+\) WEXITSTATUS 0", ctld), (task, ctld[-3000:])
        # submitit's log of the task, written from inside the allocation (SLURM_ARRAY_* in its environment)
        task_log = (tmp_path / "slurm" / ".submitit" / task / f"{task}_0_log.out").read_text()
        assert f"JobEnvironment(job_id={task}," in task_log and "Job completed successfully" in task_log, task_log
        # Hydra records the id the launcher gave the job: SLURM's, where the basic launcher gives the job number
        assert re.search(rf"^    id: '{task}'$", (tmp_path / "slurm" / str(k) / ".hydra" / "hydra.yaml").read_text(),
                         re.MULTILINE), task
        assert re.search(rf"^    id: '{k}'$", (tmp_path / "basic" / str(k) / ".hydra" / "hydra.yaml").read_text(),
                         re.MULTILINE), k
    assert not (tmp_path / "basic" / ".submitit").exists()

    # The same jobs, the same files, to the bit.
    for k, var in enumerate(NOISE):
        s, b = tmp_path / "slurm" / str(k), tmp_path / "basic" / str(k)
        summary = (s / "summary.json").read_bytes()
        assert json.loads(summary)["config"]["plant"]["obs_noise_var"] == var
        assert json.loads(summary)["config"]["episodes"] == 4
        assert summary == (b / "summary.json").read_bytes(), k
        for name in ("episodes.npz", "trajectories.npz"):
            with np.load(s / name) as x, np.load(b / name) as y:
                assert sorted(x.files) == sorted(y.files) and x.files, (k, name)
                for field in x.files:
                    np.testing.assert_array_equal(x[field], y[field], err_msg=f"job {k} {name} {field}")
