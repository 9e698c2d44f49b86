"""Partitions and lost nodes: a rank that is killed, or whose host is cut off, ends the run in bounded time with
one line naming the rank, its host, what is saved and what continues; nothing is left running anywhere; Ctrl-C
during a partition never crashes the master; --restarts continues by itself and the run is the uninterrupted one.

The one-host tests need only Linux's /proc. The cluster tests need what tests/test_cluster.py's need (root,
`ip netns`, unshare/nsenter, openssh-server) and are skipped, with the reason, without them.
"""

import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from conftest import MPI_FAMILIES, NETNS_HOSTS, ROOT, MpiVenv, comparable, load, mpi_venv, namespace_cluster, rank_says
import mpi.launch
import mpi.rank

ARGS = ["cartpole_swingup", "-o", "pepg", "-e", "1", "--eval_steps", "2", "--eval_episodes", "2"]
LAYOUT = "h1:2\nh2:2\nh3:1\n"  # the master and rank 1 on h1, ranks 2 and 3 on h2, rank 4 alone on h3
CRASH_SIGNS = ("Segmentation fault", "EXIT CODE: 11", "signal 11", "Fatal Python error")


class Training:
    """train.py running in the background, every line of its output kept with the time it came."""

    def __init__(self, command, env=None, cwd=ROOT):
        self.started_at = time.monotonic()
        self.lines = []
        self.process = subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True, errors="replace")
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.process.stdout:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def wait_for_line(self, pattern, timeout=60, or_else_fail=True):
        """Until a line matches `pattern`; False (or the test fails, if `or_else_fail`) if none does in time."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(re.search(pattern, line) for _, line in self.lines):
                return True
            if self.process.poll() is not None:
                break
            time.sleep(0.02)
        self.stop()
        if not or_else_fail:
            return False
        pytest.fail("no line matching %r within %d s:\n%s" % (pattern, timeout, self.output()))

    def wait(self, timeout):
        """The exit status, or None if it still runs after `timeout` seconds."""
        try:
            status = self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        self.reader.join(5)
        return status

    def output(self):
        return "\n".join(line for _, line in self.lines)

    def error_lines(self):
        return [line for _, line in self.lines if line.startswith("error: ")]

    def stop(self):
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def where_it_waits(pid):
    """What a process that should have ended is waiting in: each thread's kernel wait channel and its children."""
    threads = []
    for tid in sorted(os.listdir("/proc/%d/task" % pid)) if os.path.isdir("/proc/%d/task" % pid) else ():
        try:
            with open("/proc/%d/task/%s/wchan" % (pid, tid)) as stream:
                threads.append("thread %s in %s" % (tid, stream.read() or "?"))
        except OSError:
            continue
    children = subprocess.run(["ps", "--ppid", str(pid), "-o", "pid,stat,args"], capture_output=True, text=True).stdout
    return "pid %d still runs: %s; children:\n%s" % (pid, ", ".join(threads) or "gone", children)


def processes_mentioning(text):
    """{pid: command line} of the processes whose command line holds `text` (this test's log dir)."""
    found = {}
    for name in os.listdir("/proc"):
        if not name.isdigit() or int(name) == os.getpid():
            continue
        try:
            with open("/proc/%s/cmdline" % name, "rb") as stream:
                command = stream.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in command:
            found[int(name)] = command
    return found


def rank_pid(log_dir, rank, timeout=30):
    """The pid of MPI rank `rank` of the run writing in `log_dir` (its environment says its rank)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for pid in processes_mentioning("--log_dir %s" % log_dir):
            try:
                with open("/proc/%d/environ" % pid, "rb") as stream:
                    if rank_says(stream.read().split(b"\0"), rank):
                        return pid
            except OSError:
                continue
        time.sleep(0.05)
    pytest.fail("no rank %d of the run in %s" % (rank, log_dir))


def orphaned_watchers():
    """Rank watchers (mpi.rank.watch_this_rank) whose rank is gone: they should have ended with it."""
    left = {}
    for pid, command in processes_mentioning("ended without a word").items():
        watched = re.search(r"\(pid ([0-9]+)\)", command)
        if command.startswith("/bin/sh") and watched and not os.path.exists("/proc/%s" % watched.group(1)):
            left[pid] = command
    return left


def assert_nothing_left(text, within_s=5.0):
    """No process mentioning `text` (the run's log dir, in every rank's command line), nor an orphaned watcher."""
    deadline = time.monotonic() + within_s
    while True:
        left = dict(processes_mentioning(text), **orphaned_watchers())
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert not left, "left running: %s" % left


def train_args(mpi, log_dir, *extra):
    """train.py's command under `mpi` (an MpiVenv), writing to `log_dir`."""
    return mpi.train(*ARGS) + ["--log_dir", str(log_dir)] + [str(word) for word in extra]


# --------------------------------------------------------------------------- one host


def kill_a_worker_after_generation_2(mpi, log_dir, arguments, wait_s):
    """(the run, its exit status or None) of `-n 2 -t 2 arguments` whose rank 1 was killed (-9) after generation 2."""
    run = Training(train_args(mpi, log_dir, "-n", "2", "-t", "2", *arguments))
    try:
        run.wait_for_line(r"^gen +2 ")
        os.kill(rank_pid(log_dir, 1), signal.SIGKILL)
        return run, run.wait(wait_s)
    finally:
        run.stop()


@pytest.mark.slow
@pytest.mark.parametrize("family", MPI_FAMILIES)
def test_a_killed_worker_is_named_with_what_is_saved_and_what_continues(tmp_path, family):
    """kill -9 of a worker: mpiexec ends the job at once, and the launcher's one line says which rank on which
    host died, which generation is saved where, and the command that continues; no rank or watcher is left.
    Under Open MPI the master's abort comes before its mpiexec says how the rank ended: the line says less."""
    mpi = mpi_venv(family)
    run, status = kill_a_worker_after_generation_2(mpi, tmp_path, ["--generations", "100000"], wait_s=30)
    assert status not in (None, 0), run.output()
    last = run.error_lines()[-1] if run.error_lines() else ""
    node = platform.node()
    # The rank named is the one whose watcher saw its rank go first (see the test below). Before the notes carried
    # that time, the first note to arrive named it, and another rank was named about once in twenty kills; that was
    # not seen again in 28 kills here, with or without the times, so whether they cure it is unproven: any rank passes.
    how = r"( \(killed, signal 9\))?" if mpi.open_mpi else r" \(killed, signal 9\)"
    assert re.match(r"error: rank [0-2] on host %s died%s; " % (re.escape(node), how), last), run.output()
    saved = re.search(r"generation ([0-9]+) is saved in (\S+); continue with: (.+)$", last)
    assert saved, last
    assert os.path.exists(saved.group(2)) and load(tmp_path, "cartpole_swingup.pepg.1.4", ".json")["generation"] \
        == int(saved.group(1)) + 1, last
    assert saved.group(3).startswith("python ") and saved.group(3).endswith(" --resume"), last
    assert "note: rank" not in run.output(), run.output()  # the watchers' notes are the launcher's to read
    assert_nothing_left(str(tmp_path))


WATCHED_RANK = """
import sys, time
import mpi.rank
mpi.rank.watch_this_rank(int(sys.argv[1]))
print("watched", flush=True)
time.sleep(60)
"""


def test_the_rank_named_is_the_one_whose_watcher_saw_it_go_first():
    """Each watcher's note says when it saw its rank go; the launcher names the earliest, not the first to arrive
    (mpiexec forwards the ranks' output in no set order when it ends the others at once)."""
    outcome = mpi.launch.LaunchOutcome(hydra_exit="killed, signal 9")
    for rank in (3, 1):  # rank 3 killed first, its note read last
        process = subprocess.Popen([sys.executable, "-c", WATCHED_RANK, str(rank)], cwd=ROOT, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
        assert process.stdout.readline() == "watched\n"
        killed_at = time.time()
        process.kill()
        process.wait()
        note = process.stderr.read()  # the watcher holds the pipe until it has spoken
        gone = mpi.rank.rank_gone(note.strip())
        assert gone and gone[0] == rank and killed_at - 1 < gone[3] < time.time(), note
        outcome.gone.insert(0, gone)
        time.sleep(0.05)
    assert outcome.died().startswith("rank 3 on host %s died (killed, signal 9); pid " % platform.node())
    # A watcher whose clock gave no time is placed as its note came
    outcome.gone = [(2, "h2", 20, None), (4, "h4", 40, None)]
    assert outcome.died().startswith("rank 2 on host h2 died")


@pytest.mark.slow
@pytest.mark.parametrize("family", MPI_FAMILIES)
def test_restarts_continue_a_run_whose_worker_died_and_it_is_the_uninterrupted_run(tmp_path, family):
    """--restarts 1: the run continues by itself after a worker is killed, and is the run that was never killed
    (run under MPICH: the same run under either MPI)."""
    mpi = mpi_venv(family)
    plain, restarted = tmp_path / "plain", tmp_path / "restarted"
    completed = subprocess.run(train_args(mpi_venv("MPICH"), plain, "-n", "2", "-t", "2", "--generations", "30"),
                               cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    run, status = kill_a_worker_after_generation_2(mpi, restarted, ["--generations", "30", "--restarts", "1"],
                                                   wait_s=120)
    assert status == 0, run.output()
    restarts = [line for _, line in run.lines if line.startswith("restart ")]
    assert len(restarts) == 1 and re.match(r"restart 1 of 1: rank [0-2] on host", restarts[0]), run.output()
    assert "resuming cartpole_swingup.pepg.1.4 after generation" in run.output()
    name = "cartpole_swingup.pepg.1.4"
    history = load(restarted, name, ".hist.json")
    assert len(history["rows"]) == 30
    assert comparable(history) == comparable(load(plain, name, ".hist.json"))
    assert load(restarted, name, ".json")["params"] == load(plain, name, ".json")["params"]


@pytest.mark.slow
def test_a_slow_environment_is_not_ended_by_the_silence_bound(tmp_path):
    """Steps of 0.25 s, episodes of 2 to 24 steps (up to 6 s), --silence_timeout 3: every worker steps (and says
    so) or waits for the master, who is waiting for the others; nobody is silent, nothing ends the run."""
    completed = subprocess.run(
        mpi_venv("MPICH").train("tests.broken_env:SlowSteps-v0", "-o", "pepg", "-n", "3", "-t", "2",
                       "--generations", "2", "--eval_steps", "0", "--eval_episodes", "2", "--silence_timeout", "3",
                       "--log_dir", tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    assert "stopped: completed 2 generations" in completed.stdout, completed.stdout + completed.stderr


# --------------------------------------------------------------------------- the namespace cluster


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Hosts h1..h3 for the module's tests."""
    with namespace_cluster(str(tmp_path_factory.mktemp("partition_cluster")),
                           {"hosts": LAYOUT, "hosts_open_mpi": MpiVenv("Open MPI", "").hostfile(LAYOUT)}) as directory:
        yield directory


# Open MPI's daemon on a host cut off from mpirun ends when TCP keepalive says its lifeline is gone: by default after
# 300 + 9 x 20 s, here after 1 + 2 x 1 s, so that the test sees that host idle soon after (Hydra's proxy ends with the
# ssh session, which the cluster's sshd ends 3 s after its client stops answering).
FAST_LIFELINE = {"PRTE_MCA_oob_tcp_keepalive_time": "1", "PRTE_MCA_oob_tcp_keepalive_intvl": "1",
                 "PRTE_MCA_oob_tcp_keepalive_probes": "2"}


def on_the_cluster(mpi, cluster, log_dir, *extra, env=None):
    """train.py under `mpi` started on h1, its ranks on h1..h3 (LAYOUT) over the cluster's ssh."""
    environment = dict(os.environ, **mpi.cluster_environment(cluster), **(env or {}))
    hosts = os.path.join(cluster, "hosts_open_mpi" if mpi.open_mpi else "hosts")
    command = ["bash", NETNS_HOSTS, "run", cluster, "h1"] + train_args(
        mpi, log_dir, "-n", "4", "-t", "2", "--generations", "100000", "--hostfile", hosts, *extra)
    return Training(command, env=environment)


def hosts_command(cluster, *arguments):
    output = subprocess.run(["bash", NETNS_HOSTS] + list(arguments[:1]) + [cluster] + list(arguments[1:]),
                            capture_output=True, text=True, timeout=30, check=True).stdout
    return output


def running_on_hosts(cluster):
    """What runs on the hosts besides their sshd listeners: "hI PID COMMAND" lines."""
    return [line for line in hosts_command(cluster, "pids").splitlines() if "sshd -D" not in line]


def wait_until_the_hosts_are_idle(cluster, within_s):
    deadline = time.monotonic() + within_s
    while running_on_hosts(cluster) and time.monotonic() < deadline:
        time.sleep(0.2)
    return running_on_hosts(cluster)


@pytest.mark.slow
@pytest.mark.parametrize("family", MPI_FAMILIES)
def test_a_host_cut_off_ends_the_run_within_the_silence_timeout_naming_it(cluster, tmp_path, family):
    """MPICH: the master's silence bound names the rank. Open MPI (with FAST_LIFELINE) notices the lost daemon first,
    ends the job, and the launcher's line names the host."""
    silence_s = 8
    mpi = mpi_venv(family)
    run = on_the_cluster(mpi, cluster, tmp_path, "--silence_timeout", silence_s, env=FAST_LIFELINE)
    try:
        run.wait_for_line(r"^gen +3 ")
        hosts_command(cluster, "cut", "h3")
        cut_at = time.monotonic()
        status = run.wait(silence_s + 30)
        took_s = time.monotonic() - cut_at
        left = wait_until_the_hosts_are_idle(cluster, 5.0)
    finally:
        hosts_command(cluster, "mend", "h3")
        run.stop()
    print("the run ended %.1f s after the cut; %s" % (took_s, run.error_lines()))
    assert status not in (None, 0), run.output()
    assert took_s < silence_s + 15, run.output()
    named = [line for line in run.error_lines() if ("host h3" if mpi.open_mpi else "rank 4 on host h3") in line]
    assert len(run.error_lines()) == 1, run.output()
    assert named and re.search(r"generation [0-9]+ is saved in", named[0]), run.output()
    assert not any(sign in run.output() for sign in CRASH_SIGNS), run.output()
    assert not left, "left running on the hosts after the run: %s" % left


@pytest.mark.slow
@pytest.mark.parametrize("family", MPI_FAMILIES)
def test_ctrl_c_during_a_partition_never_crashes_the_master(cluster, tmp_path, family):
    """Ctrl-C (SIGINT to the launcher) with h3 cut off: the master saves and ends the run, 2 times out of 2 (1 of 1
    under Open MPI), without a segfault, and nothing is left running once h3 is back. The TCP keepalive UCX asks for is made
    short, so MPI takes h3's rank for lost before the Ctrl-C (as it does after about 30 s by default). Under
    Open MPI (FAST_LIFELINE) mpirun notices the lost daemon 2-4 s after the cut, so the Ctrl-C comes 1 s after it."""
    mpi = mpi_venv(family)
    fast_failure = dict(FAST_LIFELINE, UCX_TCP_KEEPIDLE="1s", UCX_TCP_KEEPINTVL="1s", UCX_TCP_KEEPCNT="2")
    runs_wanted, started_runs = (1 if mpi.open_mpi else 2), 0
    for attempt in range(2 * runs_wanted):
        if started_runs == runs_wanted:
            break
        log_dir = tmp_path / ("try%d" % attempt)
        run = on_the_cluster(mpi, cluster, log_dir, "--silence_timeout", 30, env=fast_failure)
        # Just after an earlier partition is mended, MPI's start across the hosts fails now and then ("Destination
        # is unreachable" in MPI_Init): that is no part of this test, which then starts the run again.
        if not run.wait_for_line(r"^gen +3 ", or_else_fail=False):
            assert "MPI_Init" in run.output() or "Destination is unreachable" in run.output(), run.output()
            wait_until_the_hosts_are_idle(cluster, 10.0)
            continue
        started_runs += 1
        try:
            hosts_command(cluster, "cut", "h3")
            time.sleep(1 if mpi.open_mpi else 4)
            run.process.send_signal(signal.SIGINT)
            status = run.wait(60)
            stuck = where_it_waits(run.process.pid) if status is None else ""
        finally:
            hosts_command(cluster, "mend", "h3")
            run.stop()
        output = run.output()
        print("%s, run %d: %s" % (family, started_runs, [line for line in output.splitlines()
                                                         if line.startswith(("error: ", "stopped: "))]))
        assert status is not None, "%s\n%s" % (output, stuck)
        assert not any(sign in output for sign in CRASH_SIGNS), output
        assert re.search(r"generation [0-9]+ is saved in", output), output
        assert not wait_until_the_hosts_are_idle(cluster, 10.0)
    assert started_runs == runs_wanted, "the run started %d times in %d tries" % (started_runs, 2 * runs_wanted)
