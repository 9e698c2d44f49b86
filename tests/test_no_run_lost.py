"""No run lost: the lock, --fresh, a full disk, a stopped master (checkpoints: test_checkpoint.py)."""

import os
import signal
import subprocess
import time

import pytest

import run_files
from conftest import (ROOT, assert_one_line_usage_error, comparable, load, rank_pid, run_train, train_command,
                      wait_for_line)
import training.launcher

GAME = "cartpole_swingup"
QUICK = [GAME, "-n", "2", "-t", "4", "-e", "1", "--eval_episodes", "2", "--sigma_init", "0.5"]
NAME = "cartpole_swingup.cma.1.8"


def popen_train(arguments, log_dir, env=None):
    return subprocess.Popen(train_command(arguments, log_dir), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, env=env)


@pytest.mark.slow
def test_of_two_simultaneous_starts_one_runs_and_the_other_names_the_holder(tmp_path):
    for attempt in range(2):
        processes = [popen_train(QUICK + ["--generations", "3", "--fresh"], tmp_path) for _ in range(2)]
        outcomes = sorted((process.wait(timeout=120), process.stderr.read()) for process in processes)
        assert [status for status, _ in outcomes] == [0, 2], outcomes
        refusal = outcomes[1][1]
        assert "is in use by the run of pid" in refusal and "on host" in refusal and "Traceback" not in refusal
        assert [row[0] for row in load(tmp_path, NAME, ".hist.json")["rows"]] == [0, 1, 2]
        assert not os.path.exists(tmp_path / (NAME + ".replaced")), attempt


def test_a_lock_left_by_a_killed_run_does_not_block_the_next(tmp_path):
    process = popen_train(QUICK, tmp_path)
    wait_for_line(process, "gen    1")
    os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=30)
    time.sleep(1)  # the ranks die with their session
    resumed = run_train(QUICK + ["--resume", "--generations", "4"], tmp_path)
    assert "resuming" in resumed.stdout


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    """A finished 2-generation run: its log dir and its checkpoint's contents."""
    log_dir = tmp_path_factory.mktemp("saved")
    run_train(QUICK + ["--generations", "2"], log_dir)
    return log_dir, run_files.read_checkpoint(str(log_dir / (NAME + ".ckpt")))


@pytest.mark.slow
def test_the_launcher_counts_the_generations_of_the_mean_file_it_names(tmp_path, saved_run):
    """The launcher's message after a failure names NAME.json and the generation in it: the checkpoint's count when
    both are whole, and the file's own when a kill fell between the checkpoint and it (one generation behind)."""
    saved_dir, _ = saved_run
    current = str(saved_dir / (NAME + ".json"))
    assert training.launcher.generations_in_mean_file(current) == training.launcher.saved_generations(
        str(saved_dir / (NAME + ".ckpt"))) == 2
    behind = load(saved_dir, NAME, ".json")
    behind["generation"] = 1
    run_files.write_json(str(tmp_path / "behind.json"), behind)
    assert training.launcher.generations_in_mean_file(str(tmp_path / "behind.json")) == 1
    (tmp_path / "torn.json").write_bytes(open(current, "rb").read()[:100])
    assert training.launcher.generations_in_mean_file(str(tmp_path / "torn.json")) is None
    assert training.launcher.generations_in_mean_file(str(tmp_path / "missing.json")) is None


@pytest.mark.slow
def test_fresh_keeps_the_old_run_aside_until_the_new_one_has_a_generation(tmp_path):
    slow = QUICK + ["-e", "100"]  # a generation of a few seconds
    slow_name = "cartpole_swingup.cma.100.8"
    run_train(slow + ["--generations", "1"], tmp_path)
    old_history = load(tmp_path, slow_name, ".hist.json")
    aside = tmp_path / (slow_name + ".replaced")
    # Killed before its first generation: the old files wait aside, and --resume says where.
    process = popen_train(slow + ["--generations", "1", "--fresh"], tmp_path)
    wait_for_line(process, "--fresh: the old run's files are in")
    os.kill(rank_pid(tmp_path, 0), signal.SIGKILL)  # no chance to put anything back
    process.wait(timeout=30)
    assert load(aside, slow_name, ".hist.json") == old_history and not os.path.exists(tmp_path / (slow_name + ".hist.json"))
    assert_one_line_usage_error(run_train(slow + ["--resume"], tmp_path, expect_status=None), str(aside))
    for name in os.listdir(aside):
        os.replace(aside / name, tmp_path / name)
    # Stopped by Ctrl-C before its first generation: the old files are put back.
    process = popen_train(slow + ["--generations", "1", "--fresh"], tmp_path)
    wait_for_line(process, "--fresh: the old run's files are in")
    os.kill(process.pid, signal.SIGINT)
    stdout, _ = process.communicate(timeout=60)
    if "back in" in stdout:  # else the generation finished first, which is the case below
        assert load(tmp_path, slow_name, ".hist.json") == old_history and not aside.exists()
    # Once the new run has its generation, the old one is gone.
    run_train(slow + ["--generations", "1", "--fresh"], tmp_path)
    assert not aside.exists() and load(tmp_path, slow_name, ".hist.json") != old_history


@pytest.mark.slow
def test_a_stopped_master_is_not_taken_for_a_silent_worker(tmp_path):
    process = popen_train(QUICK + ["--job_timeout", "3", "--generations", "400"], tmp_path)
    wait_for_line(process, "gen    1")
    master = rank_pid(tmp_path, 0)
    os.kill(master, signal.SIGSTOP)
    time.sleep(6)
    os.kill(master, signal.SIGCONT)
    wait_for_line(process, "gen   10")
    os.kill(process.pid, signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 0, stdout + stderr
    assert "the master was not running for" in stderr and "returned nothing" not in stderr


@pytest.mark.slow
def test_a_worker_waiting_for_its_resync_ends_when_the_master_goes_silent(tmp_path):
    # The one worker's replica drifts, so its first job finds a digest it cannot match: it waits 3 s, asks for
    # the master's state and waits for it. The master is stopped before the request comes.
    drifting = dict(os.environ, TRAIN_TEST_PERTURB_REPLICA_OF_RANK="1", TRAIN_TEST_RESYNC_DELAY_S="3")
    process = popen_train([GAME, "-n", "1", "-t", "8", "-e", "1", "--silence_timeout", "3", "--generations", "400"],
                          tmp_path, env=drifting)
    wait_for_line(process, NAME + ":")
    master = rank_pid(tmp_path, 0)
    time.sleep(1.5)
    os.kill(master, signal.SIGSTOP)
    try:
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:  # the worker never gave up: end the whole run, which the master would go on with
            os.killpg(process.pid, signal.SIGKILL)
        try:
            os.kill(master, signal.SIGCONT)
        except ProcessLookupError:
            pass
    assert process.returncode != 0
    assert "error: rank 1 on host" in stderr and "has heard nothing from the master" in stderr, stderr
    assert len(stderr.splitlines()) == 1, stderr


def can_mount_tmpfs(directory):
    if os.geteuid() != 0:
        return "needs root to mount a small tmpfs"
    status = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(directory)], capture_output=True,
                            text=True)
    return None if status.returncode == 0 else "cannot mount a tmpfs here: " + status.stderr.strip()


@pytest.mark.slow
def test_a_full_disk_ends_the_run_in_one_line_and_resume_continues_once_there_is_room(tmp_path):
    log_dir = tmp_path / "small"
    log_dir.mkdir()
    reason = can_mount_tmpfs(log_dir)
    if reason:
        pytest.skip(reason)
    try:
        process = popen_train(QUICK + ["-o", "pepg", "--generations", "400"], log_dir)
        wait_for_line(process, "gen    2")
        with open(log_dir / "filler", "wb") as filler:
            try:
                while True:
                    filler.write(b"\0" * 65536)
                    filler.flush()
            except OSError:
                pass
        _, stderr = process.communicate(timeout=120)
        assert process.returncode != 0
        assert "Traceback" not in stderr
        [line] = stderr.splitlines()  # the one line, and nothing of MPI_Abort's after it
        assert line.startswith("error: ") and "No space left on device" in line
        assert str(log_dir) in line and "--resume" in line
        assert "is safely on disk" in line
        assert not [name for name in os.listdir(log_dir) if name.startswith(".tmp-")]
        saved = load(log_dir, "cartpole_swingup.pepg.1.8", ".hist.json")  # whole
        os.unlink(log_dir / "filler")
        resumed = run_train(QUICK + ["-o", "pepg", "--resume", "--generations", str(len(saved["rows"]) + 2)], log_dir)
        assert "resuming" in resumed.stdout
        straight = tmp_path / "straight"
        run_train(QUICK + ["-o", "pepg", "--generations", str(len(saved["rows"]) + 2)], straight)
        assert comparable(load(log_dir, "cartpole_swingup.pepg.1.8", ".hist.json")) == comparable(
            load(straight, "cartpole_swingup.pepg.1.8", ".hist.json"))
    finally:
        subprocess.run(["umount", "-l", str(log_dir)], capture_output=True)
