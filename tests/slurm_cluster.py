"""A throw-away single-node SLURM cluster on localhost, for tests/test_slurm.py.

What it does (docs/scale-out.md shows the same steps as shell commands):

* installs Debian's ``slurm-wlm`` and ``munge`` with apt-get when they are missing
  (``--no-install-recommends``; package scripts may not start services: a
  ``/usr/sbin/policy-rc.d`` that says no is put in place for the install when there is none,
  and removed after it);
* writes ``slurm.conf`` and ``cgroup.conf`` for one node (this machine, at 127.0.0.1) with
  the CPUs and memory ``slurmd -C`` reports, one partition, no accounting, no cgroup
  enforcement (``proctrack/linuxproc``, ``task/none``, ``jobacct_gather/none``), on two
  free TCP ports, so that it runs in a container without systemd and beside any other SLURM;
* creates a munge key and starts ``munged``, ``slurmctld`` and ``slurmd`` in the foreground
  (``-F``/``-D``) as child processes, so their pids are known, and waits for the node to be idle;
* keeps every key, socket, pid, state, spool and log file in one folder (``root``).

The daemons get SIGTERM should the test process die without its tear-down (``PR_SET_PDEATHSIG``).
:meth:`SlurmCluster.stop` cancels the cluster's jobs, stops the three daemons by pid (SIGTERM,
then SIGKILL after a grace period) and then looks for stray processes: every process it or
its daemons started carries ``CARX_TEST_SLURM_ROOT=<root>`` in its environment (slurmstepd,
slurmscriptd, the jobs, the launcher). Any left is killed by pid and reported as an error.
"""

from __future__ import annotations

import ctypes
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

PACKAGES = ("slurm-wlm", "munge")
PROGRAMS = ("mungekey", "munged", "munge", "unmunge", "slurmctld", "slurmd", "sinfo", "squeue", "sbatch", "srun",
            "scancel")
PARTITION = "carx"
MARKER = "CARX_TEST_SLURM_ROOT"
NODE_KEYS = ("CPUs", "Boards", "SocketsPerBoard", "CoresPerSocket", "ThreadsPerCore", "RealMemory")
POLICY_RC_D = Path("/usr/sbin/policy-rc.d")


class ClusterError(RuntimeError):
    """The cluster could not be installed, started or cleanly stopped."""


def skip_reason() -> str | None:
    """Why this machine cannot host the cluster at all (None: it can; any later problem is a failure)."""
    if os.geteuid() != 0:
        return "the single-node SLURM test installs packages and starts daemons: it needs root"
    absent = [tool for tool in ("apt-get", "dpkg", "dpkg-query") if shutil.which(tool) is None]
    if absent:
        return f"the single-node SLURM test installs Debian's slurm-wlm and munge: {', '.join(absent)} not found"
    return None


def missing_packages(packages=PACKAGES) -> list[str]:
    missing = []
    for name in packages:
        out = subprocess.run(["dpkg-query", "-W", "-f=${Status}", name], capture_output=True, text=True)
        if out.returncode != 0 or not out.stdout.endswith("install ok installed"):
            missing.append(name)
    return missing


def _tail(path: Path, lines: int = 40) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError as err:
        return f"({err.strerror or err})"
    return "\n".join(text[-lines:]) or "(empty)"


def _free_ports(count: int) -> list[int]:
    socks = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _marked_pids(root: Path) -> list[int]:
    """Processes whose environment carries MARKER=root: started by this cluster or through it."""
    needle = f"{MARKER}={root}".encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes().split(b"\0")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if needle in environ and state != "Z":
            pids.append(int(entry.name))
    return pids


def _terminate_with_parent() -> None:
    """In a daemon's child process before exec: SIGTERM when the test process dies (even by SIGKILL)."""
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG (Linux)


def terminate_as_interrupt(signum, frame):
    """A SIGTERM handler for the test process: end the test as Ctrl-C does, so tear-down still runs."""
    raise KeyboardInterrupt(f"signal {signum}")


def _describe(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        cmd = "?"
    return f"{pid} ({cmd})"


class SlurmCluster:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.conf = self.root / "slurm.conf"
        self.logs = self.root / "log"
        self.munge_socket = self.root / "munge" / "munge.socket.2"
        self.node = socket.gethostname().split(".")[0]
        self.partition = PARTITION
        self.node_config: dict[str, str] = {}
        self.procs: dict[str, subprocess.Popen] = {}
        self.install_seconds = 0.0
        #: set by the test's fixture when start() failed (the test then fails with it)
        self.failure: str | None = None
        #: what a client (sinfo, sbatch, the launcher) needs in its environment to talk to this cluster
        self.env = {"SLURM_CONF": str(self.conf), MARKER: str(self.root)}

    # ---- set-up -------------------------------------------------------------------------------
    def start(self) -> None:
        for sub in ("munge", "state", "spool", "log"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        os.chmod(self.root, 0o755)  # munged checks the socket's folders
        os.chmod(self.root / "munge", 0o755)
        self.install()
        absent = [p for p in PROGRAMS if shutil.which(p) is None]
        if absent:
            raise ClusterError(f"installed {' '.join(PACKAGES)} but {', '.join(absent)} not found on PATH")
        self._start_munge()
        self._write_config()
        self._spawn("slurmctld", ["slurmctld", "-D", "-f", str(self.conf)])
        self._spawn("slurmd", ["slurmd", "-D", "-f", str(self.conf), "-N", self.node])
        self._wait(self._node_idle, 60, f"node {self.node} idle in sinfo")

    def install(self) -> None:
        missing = missing_packages()
        if not missing:
            return
        t0 = time.monotonic()
        log = self.logs / "apt-get.log"
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        cmd = ["apt-get", "install", "-y", "-qq", "--no-install-recommends", "-o", "Dpkg::Use-Pty=0", *missing]
        made_policy = not POLICY_RC_D.exists()
        if made_policy:  # package scripts would otherwise start munge/slurm services that nobody stops
            POLICY_RC_D.write_text("#!/bin/sh\n"
                                   "# tests/slurm_cluster.py (carx-jax): no service starts while it installs\n"
                                   "exit 101\n")
            POLICY_RC_D.chmod(0o755)
        try:
            with log.open("a") as out:
                ok = subprocess.run(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    timeout=600).returncode == 0
                if not ok:  # an old package list: refresh it once
                    subprocess.run(["apt-get", "update", "-qq"], env=env, stdout=out, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, timeout=600)
                    ok = subprocess.run(cmd, env=env, stdout=out, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, timeout=600).returncode == 0
        except subprocess.TimeoutExpired as err:
            raise ClusterError(f"{' '.join(err.cmd)} timed out; {log}:\n{_tail(log)}") from None
        finally:
            if made_policy:
                POLICY_RC_D.unlink(missing_ok=True)
        self.install_seconds = time.monotonic() - t0
        if not ok or missing_packages():
            raise ClusterError(f"could not install {' '.join(missing)}; {log}:\n{_tail(log)}")

    def _start_munge(self) -> None:
        key = self.root / "munge" / "munge.key"
        out = subprocess.run(["mungekey", "--create", f"--keyfile={key}"], capture_output=True, text=True)
        if out.returncode != 0:
            raise ClusterError(f"mungekey failed: {out.stderr.strip()}")
        munge_dir = self.root / "munge"
        # --force: munged refuses to run as root without it
        self._spawn("munged", ["munged", "--foreground", "--force", f"--socket={self.munge_socket}",
                               f"--key-file={key}", f"--pid-file={munge_dir / 'munged.pid'}",
                               f"--seed-file={munge_dir / 'munged.seed'}", f"--log-file={self.logs / 'munged.log'}"])

        def credential_round_trip():
            enc = subprocess.run(["munge", "-n", "-S", str(self.munge_socket)], capture_output=True)
            if enc.returncode != 0:
                return False
            return subprocess.run(["unmunge", "-S", str(self.munge_socket)], input=enc.stdout,
                                  capture_output=True).returncode == 0

        self._wait(credential_round_trip, 20, "a munge credential to encode and decode")

    def _write_config(self) -> None:
        out = subprocess.run(["slurmd", "-C"], capture_output=True, text=True)
        fields = dict(re.findall(r"(\w+)=(\S+)", out.stdout.splitlines()[0] if out.stdout else ""))
        if out.returncode != 0 or any(k not in fields for k in NODE_KEYS):
            raise ClusterError(f"slurmd -C did not report this node's hardware: {out.stdout}{out.stderr}")
        self.node_config = {k: fields[k] for k in NODE_KEYS}
        cpus, memory = int(fields["CPUs"]), int(fields["RealMemory"])
        ctld_port, d_port = _free_ports(2)
        r = self.root
        hardware = " ".join(f"{k}={v}" for k, v in self.node_config.items())
        self.conf.write_text(f"""\
# One node (this machine) for tests/test_slurm.py; written by tests/slurm_cluster.py.
ClusterName=carxtest
SlurmctldHost={self.node}(127.0.0.1)
SlurmctldPort={ctld_port}
SlurmdPort={d_port}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={self.munge_socket}
StateSaveLocation={r / 'state'}
SlurmdSpoolDir={r / 'spool'}
SlurmctldPidFile={r / 'slurmctld.pid'}
SlurmdPidFile={r / 'slurmd.pid'}
SlurmctldLogFile={self.logs / 'slurmctld.log'}
SlurmdLogFile={self.logs / 'slurmd.log'}
SlurmctldDebug=info
SlurmdDebug=info
MailProg=/bin/true
# no cgroups, no systemd: processes are tracked through /proc, tasks are not bound
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
# no accounting (sacct answers "accounting storage is disabled"; submitit then relies on its result files)
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
# a job that asks for no memory gets its share per CPU, not the whole node
DefMemPerCPU={memory // cpus}
ReturnToService=2
KillWait=5
NodeName={self.node} NodeAddr=127.0.0.1 {hardware} State=UNKNOWN
PartitionName={self.partition} Nodes={self.node} Default=YES MaxTime=INFINITE State=UP
""")
        (self.root / "cgroup.conf").write_text("""\
# slurmd loads a cgroup plugin at start even when nothing uses it; nothing is constrained
CgroupPlugin=autodetect
ConstrainCores=no
ConstrainDevices=no
ConstrainRAMSpace=no
ConstrainSwapSpace=no
""")

    def _spawn(self, name: str, cmd: list[str]) -> None:
        out = (self.logs / f"{name}.out").open("ab")
        try:
            self.procs[name] = subprocess.Popen(cmd, env={**os.environ, **self.env}, stdout=out,
                                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                                start_new_session=True, preexec_fn=_terminate_with_parent)
        finally:
            out.close()

    def _wait(self, ready, seconds: float, what: str) -> None:
        deadline = time.monotonic() + seconds
        while True:
            for name, proc in self.procs.items():
                if proc.poll() is not None:
                    raise ClusterError(f"{name} exited with status {proc.returncode} while waiting for {what}")
            if ready():
                return
            if time.monotonic() > deadline:
                raise ClusterError(f"no {what} after {seconds} s")
            time.sleep(0.3)

    def _node_idle(self) -> bool:
        return self.client(["sinfo", "-h", "-N", "-p", self.partition, "-o", "%T"]).stdout.strip() == "idle"

    # ---- use ----------------------------------------------------------------------------------
    def client(self, cmd: list[str], timeout: float = 30) -> subprocess.CompletedProcess:
        return subprocess.run(cmd, env={**os.environ, **self.env}, capture_output=True, text=True, timeout=timeout)

    def job_ids(self, fmt: str = "%i") -> list[str]:
        """Jobs pending, running or completing (squeue's default states); fmt %F: their array's job id."""
        out = self.client(["squeue", "-h", "-o", fmt])
        if out.returncode != 0:
            raise ClusterError(f"squeue failed: {out.stderr.strip()}")
        return out.stdout.split()

    def wait_for_empty_queue(self, seconds: float = 30) -> list[str]:
        """Wait until no job is left (a job's result file can appear before SLURM has finished it)."""
        deadline = time.monotonic() + seconds
        while (jobs := self.job_ids()) and time.monotonic() < deadline:
            time.sleep(0.5)
        return jobs

    def controller_log(self) -> str:
        return (self.logs / "slurmctld.log").read_text(errors="replace")

    def log_tails(self, lines: int = 30) -> str:
        # *.out: the daemons' own stdout/stderr (in the foreground they repeat their log there, and a
        # configuration error before the log file opens shows only there)
        names = [("apt-get.log", lines), ("munged.log", lines), ("munged.out", 10), ("slurmctld.log", lines),
                 ("slurmctld.out", 10), ("slurmd.log", lines), ("slurmd.out", 10)]
        return "\n".join(f"--- {self.logs / n} (last {k} lines)\n{_tail(self.logs / n, k)}"
                         for n, k in names if (self.logs / n).exists())

    # ---- tear-down ----------------------------------------------------------------------------
    def stop(self) -> None:
        """Cancel the jobs, stop the daemons this object started, then make sure nothing of the cluster is left."""
        problems = []
        ctld = self.procs.get("slurmctld")
        if ctld is not None and ctld.poll() is None:
            try:
                jobs = self.job_ids()
                if jobs:
                    problems.append(f"jobs still queued or running at tear-down: {' '.join(jobs)} (cancelled)")
                    # by array (squeue shows pending tasks as 1_[2-5%6], which scancel does not take)
                    out = self.client(["scancel", *sorted(set(self.job_ids("%F")))])
                    if out.returncode != 0:
                        problems.append(f"scancel: {out.stderr.strip()}")
                    left = self.wait_for_empty_queue(20)
                    if left:
                        problems.append(f"jobs left 20 s after scancel: {' '.join(left)}")
            except (ClusterError, subprocess.SubprocessError) as err:
                problems.append(f"could not cancel the jobs: {err}")
        for name in ("slurmd", "slurmctld", "munged"):  # the reverse of the start order
            proc = self.procs.get(name)
            if proc is None or proc.poll() is not None:
                continue
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                problems.append(f"{name} (pid {proc.pid}) ignored SIGTERM for 20 s: killed")
                proc.kill()
                proc.wait(timeout=20)
        deadline = time.monotonic() + 10  # slurmstepd and slurmscriptd end shortly after their daemons
        while _marked_pids(self.root) and time.monotonic() < deadline:
            time.sleep(0.2)
        strays = _marked_pids(self.root)
        if strays:
            problems.append("stray processes after the daemons stopped (killed): "
                            + "; ".join(_describe(p) for p in strays))
            for pid in strays:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        if problems:
            raise ClusterError("\n".join(problems))
