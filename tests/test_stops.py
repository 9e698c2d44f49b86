"""Stops and long evaluations (issue 23): a stop answered between env steps, an error said in one line on stderr
with nothing of the MPI library's after it, timeouts too short to mean anything refused, an evaluation's progress.

The slow envs are tests/broken_env.py's LongEpisodes-v0 (20 s episodes of 5 ms steps that sleep, as slow as
bullet_minitaur's) and MediumEpisodes-v0 (3 s); --train_max_steps keeps their training episodes short, so the time
goes to the evaluations, which play the env's whole episode.
"""

import io
import os
import pty
import signal
import subprocess
import threading
import time

import pytest

import run_files
import mpi.launch
from conftest import (ROOT, assert_one_line_usage_error, default_stop_signals, load, rank_pid, run_train,
                      start_train, train_command, wait_for_line)

LONG = "tests.broken_env:LongEpisodes-v0"
LONG_NAME = "tests.broken_env_LongEpisodes-v0.cma.1.8"
MEDIUM = "tests.broken_env:MediumEpisodes-v0"
# Short training episodes, the at-stop evaluation of whole ones: 4 episodes of 20 s on 2 workers take 40 s.
STOP_EVALUATION = [LONG, "-n", "2", "-t", "4", "--train_max_steps", "10", "--generations", "1", "--eval_episodes", "4"]
STOP_BOUND_S = 3.0  # what a stop may take, signal to exit; the old way waited for the episode (or STOP_GRACE_S, 10 s)


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_during_the_evaluation_at_the_stop_of_a_slow_env_is_answered_at_once(tmp_path, signum):
    process = start_train(STOP_EVALUATION, tmp_path, preexec_fn=default_stop_signals)
    wait_for_line(process, "evaluating the mean over 4 fresh episodes", deadline_s=120)
    time.sleep(1.0)  # both workers well into a 20 s episode
    process.send_signal(signum)
    signalled_at = time.monotonic()
    stdout, stderr = process.communicate(timeout=60)
    took_s = time.monotonic() - signalled_at
    print("the stop took %.2f s after the signal" % took_s)
    assert took_s < STOP_BOUND_S, (took_s, stdout, stderr)
    assert process.returncode == 0, stdout + stderr  # as any stop
    assert stderr == "", stderr  # no "still in an episode", no MPI_Abort
    assert "skipped the evaluation at the stop" in stdout
    [stopped] = [line for line in stdout.splitlines() if line.startswith("stopped: ")]
    assert stopped.startswith("stopped: completed 1 generations; generation 0 is saved in"), stopped
    assert [row[0] for row in load(tmp_path, LONG_NAME, ".hist.json")["rows"]] == [0]
    assert load(tmp_path, LONG_NAME, ".json")["generation"] == 1
    assert os.path.exists(run_files.run_paths(str(tmp_path), LONG_NAME)["checkpoint"])


def test_a_stop_in_the_first_generation_of_a_slow_env_is_answered_at_once(tmp_path):
    # Training episodes of 20 s: no generation completes before the Ctrl-C.
    process = start_train([LONG, "-n", "2", "-t", "4"], tmp_path, preexec_fn=default_stop_signals)
    wait_for_line(process, LONG_NAME + ":", deadline_s=120)
    time.sleep(2.0)
    process.send_signal(signal.SIGINT)
    signalled_at = time.monotonic()
    stdout, stderr = process.communicate(timeout=60)
    took_s = time.monotonic() - signalled_at
    print("the stop took %.2f s after the signal" % took_s)
    assert took_s < STOP_BOUND_S, (took_s, stdout, stderr)
    assert process.returncode == 0 and stderr == "", stdout + stderr
    assert "stopped: interrupted by signal 2 (SIGINT) before any generation completed" in stdout


def assert_one_error_line(completed_stderr, *fragments):
    """stderr is one `error: ` line holding every fragment: no traceback, no MPI_Abort notice after it."""
    lines = completed_stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), completed_stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.mark.slow
def test_a_worker_that_failed_ends_the_run_in_one_line_on_stderr(tmp_path):
    completed = run_train(["tests.broken_env:BrokenAfterSteps-v0", "-n", "2", "-t", "4", "--generations", "5"],
                          tmp_path, expect_status=1, timeout=60)
    assert_one_error_line(completed.stderr, "failed in", "episode seed", "simulated physics failure")
    # The traceback is not lost: it is in the run's output, where a log file keeps it.
    assert "the traceback of the failure on the worker:" in completed.stdout
    assert 'raise RuntimeError("simulated physics failure")' in completed.stdout
    assert "MPI_Abort" not in completed.stdout + completed.stderr


@pytest.mark.slow
def test_a_silent_worker_ends_the_run_in_one_line_on_stderr(tmp_path):
    completed = run_train(["tests.broken_env:HangsInStep-v0", "-n", "2", "-t", "4", "--generations", "5",
                           "--job_timeout", "2"], tmp_path, expect_status=1, timeout=60)
    assert_one_error_line(completed.stderr, "has returned nothing for 2 s", "--job_timeout")
    assert "MPI_Abort" not in completed.stdout


@pytest.mark.slow
def test_a_killed_worker_ends_the_run_in_one_line_and_none_of_mpiexecs_block(tmp_path):
    process = start_train(["cartpole_swingup", "-n", "2", "-t", "4", "--generations", "100000"], tmp_path)
    wait_for_line(process, "gen    2", deadline_s=120)
    os.kill(rank_pid(tmp_path, 1), signal.SIGKILL)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode != 0
    assert_one_error_line(stderr, "rank 1 on host", "died (killed, signal 9)", "--resume")
    for chatter in ("BAD TERMINATION", "YOUR APPLICATION TERMINATED", "=====", "FAQ page"):
        assert chatter not in stdout, stdout[-2000:]


def chatter_through_the_reader(text, said_first=None):
    """What the launcher's reader of mpiexec's output forwards of `text`, after a rank's line `said_first`."""
    outcome = mpi.launch.LaunchOutcome()
    if said_first is not None:
        outcome.errors.append(said_first)
    read_end, write_end = os.pipe()
    forwarded = io.BytesIO()
    reader = mpi.launch._OutputReader(os.fdopen(read_end, "rb"), forwarded, lambda line: False,
                                      mpi.launch._MpiChatter(outcome))
    with os.fdopen(write_end, "wb") as pipe:
        pipe.write(text.encode())
    reader.thread.join(10)
    return forwarded.getvalue().decode()


OPEN_MPI_ABORT = """\
--------------------------------------------------------------------------
MPI_ABORT was invoked on rank 0 in communicator MPI_COMM_WORLD
  Proc: [[29081,1],0]
  Errorcode: 1

NOTE: invoking MPI_ABORT causes Open MPI to kill all MPI processes.
You may or may not see output from other processes, depending on
exactly when Open MPI kills them.
--------------------------------------------------------------------------
--------------------------------------------------------------------------
prterun has exited due to process rank 0 with PID 0 on node vm calling
"abort". This may have caused other processes in the application to be
terminated by signals sent by prterun (as reported here).
--------------------------------------------------------------------------
[vm:12345] 1 more process has sent help message help-mpi-api.txt / mpi-abort
[vm:12345] Set MCA parameter "orte_base_help_aggregate" to 0 to see all help / error messages
"""
MPICH_ABORT = "Abort(1) on node 0 (rank 0 in comm 0): application called MPI_Abort(MPI_COMM_WORLD, 1) - process 0\n"
HYDRA_BAD_TERMINATION = """
===================================================================================
=   BAD TERMINATION OF ONE OF YOUR APPLICATION PROCESSES
=   PID 3910 RUNNING AT vm
=   EXIT CODE: 9
=   CLEANING UP REMAINING PROCESSES
=   YOU CAN IGNORE THE BELOW CLEANUP MESSAGES
===================================================================================
YOUR APPLICATION TERMINATED WITH THE EXIT STRING: Killed (signal 9)
This typically refers to a problem with your application.
Please see the FAQ page for debugging suggestions
"""


def test_the_launcher_drops_every_mpis_account_of_a_job_a_rank_ended_but_nothing_of_the_run():
    said = "error: cannot write x in log (No space left on device): ...; once there is room, continue with --resume"
    for chatter in (OPEN_MPI_ABORT, MPICH_ABORT, HYDRA_BAD_TERMINATION):
        assert chatter_through_the_reader(chatter, said_first=said) == ""
    # A block naming an abort or a bad termination is MPI's, whoever spoke first; and what follows it is dropped too.
    assert chatter_through_the_reader(OPEN_MPI_ABORT) == ""
    assert chatter_through_the_reader(HYDRA_BAD_TERMINATION) == "\n"  # the blank line before the block came first
    # Before a rank said why the job ends, MPI's lines are what there is to read: they pass.
    assert chatter_through_the_reader(MPICH_ABORT) == MPICH_ABORT
    run_lines = "gen    0  mean 1.0\n" + "-" * 30 + "\na table between rules\n" + "-" * 30 + "\nlast, unended"
    assert chatter_through_the_reader(run_lines) == run_lines
    assert chatter_through_the_reader("-" * 30 + "\na rule that opens no block\n") == \
        "-" * 30 + "\na rule that opens no block\n"


@pytest.mark.parametrize("flag, value", [("--job_timeout", "1e-9"), ("--job_timeout", "0.5"),
                                         ("--silence_timeout", "1e-9")])
def test_timeouts_too_short_to_mean_anything_are_refused_in_one_line(tmp_path, flag, value):
    completed = run_train(["cartpole_swingup", flag, value], tmp_path, expect_status=None, timeout=60)
    assert_one_line_usage_error(completed, flag, "from ")
    assert len(completed.stderr.splitlines()) == 1, completed.stderr


# An evaluation in the generation (--eval_steps 1): 6 episodes of 3 s on 2 workers, about 9 s.
PROGRESS = [MEDIUM, "-n", "2", "-t", "4", "--train_max_steps", "10", "--generations", "1", "--eval_steps", "1",
            "--eval_episodes", "6"]


@pytest.mark.slow
def test_an_evaluation_shows_its_progress_in_a_line_every_few_seconds_in_a_log(tmp_path):
    completed = run_train(PROGRESS, tmp_path, timeout=120)
    progress = [line for line in completed.stdout.splitlines() if line.startswith("evaluating: ")]
    assert 1 <= len(progress) <= 4, completed.stdout  # one every 5 s
    assert all(line.endswith(" left") and "/6 episodes, about " in line for line in progress[1:]), progress
    assert "\x1b" not in completed.stdout  # no terminal: no redrawing
    assert completed.stderr == "", completed.stderr


@pytest.mark.slow
def test_an_evaluation_redraws_one_progress_line_on_a_terminal(tmp_path):
    controller, terminal = pty.openpty()
    process = subprocess.Popen(train_command(PROGRESS, tmp_path), cwd=ROOT, stdout=terminal, stderr=subprocess.PIPE,
                               stdin=subprocess.DEVNULL)
    os.close(terminal)
    shown = bytearray()

    def read_terminal():
        while True:
            try:
                chunk = os.read(controller, 65536)
            except OSError:  # EIO: every writer is gone
                return
            if not chunk:
                return
            shown.extend(chunk)

    reader = threading.Thread(target=read_terminal, daemon=True)
    reader.start()
    _, stderr = process.communicate(timeout=120)
    reader.join(10)
    os.close(controller)
    text = shown.decode(errors="replace").replace("\r\n", "\n")
    assert process.returncode == 0, text + stderr
    redraws = text.count("\x1b[1A\x1b[2K")
    assert redraws >= 4, text  # one line, drawn again as the evaluation goes
    assert "evaluated 6/6 episodes in " in text, text  # and left saying what it did
    assert text.index("evaluated 6/6 episodes in ") < text.index("gen    0 "), text
