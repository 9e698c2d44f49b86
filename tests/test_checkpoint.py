"""Checkpoints hold only data: nothing in one can run, every damaged or foreign one is refused in one line
before any rank starts, the old pickle format is refused and converted only when asked, and a resumed run is
the uninterrupted one for every optimizer and layout."""

import contextlib
import copy
import glob
import hashlib
import json
import os
import pickle
import random
import re
import signal
import subprocess
import time

import pytest

import run_files
from conftest import ROOT, assert_one_line_usage_error, comparable, descendants, load, run_train, train_command

GAME = "cartpole_swingup"
QUICK = [GAME, "-n", "2", "-t", "4", "-e", "1", "--eval_episodes", "2", "--sigma_init", "0.5"]
NAME = "cartpole_swingup.cma.1.8"
REFUSAL_LIMIT = 1000  # characters: a refusal quotes at most a few hundred of what it refused


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    """A finished 2-generation run and the same run for 4 generations: their log dirs and the first's checkpoint."""
    log_dir, straight = tmp_path_factory.mktemp("saved"), tmp_path_factory.mktemp("straight")
    run_train(QUICK + ["--generations", "2"], log_dir)
    run_train(QUICK + ["--generations", "4"], straight)
    return log_dir, run_files.read_checkpoint(str(log_dir / (NAME + ".ckpt"))), straight


def resume_with(tmp_path, data, saved_dir, file_name=NAME + ".ckpt"):
    """`--resume` of a copy of the saved run in `saved_dir` whose checkpoint file `file_name` holds `data`."""
    (tmp_path / (NAME + ".rows.jsonl")).write_bytes((saved_dir / (NAME + ".rows.jsonl")).read_bytes())
    (tmp_path / file_name).write_bytes(data)
    return run_train(QUICK + ["--resume", "--generations", "4"], tmp_path, expect_status=None, timeout=60)


def assert_refused_before_any_rank(completed, *fragments):
    assert_one_line_usage_error(completed, *fragments)
    assert len(completed.stderr) < REFUSAL_LIMIT, completed.stderr[:2000]
    assert "ranks per host" not in completed.stdout  # refused by the launcher, before mpiexec


class RunsAShellCommand:
    """What a hostile pickle holds: unpickling it runs `touch VICTIM`."""

    def __init__(self, victim):
        self.victim = victim

    def __reduce__(self):
        return os.system, ("touch %s" % self.victim,)


def legacy_bytes(checkpoint):
    """A checkpoint in train.py's old format: a checksum line, then a pickle."""
    payload = pickle.dumps(checkpoint, protocol=pickle.HIGHEST_PROTOCOL)
    return run_files.LEGACY_CHECKPOINT_HEADER + hashlib.blake2b(payload, digest_size=16).hexdigest().encode() + \
        b"\n" + payload


def test_a_pickle_that_runs_a_command_is_refused_everywhere_and_runs_nothing(tmp_path, saved_run):
    log_dir, checkpoint, _ = saved_run
    victim = tmp_path / "created-by-the-checkpoint"
    payload = RunsAShellCommand(victim)
    hostile = {"header and checksum": legacy_bytes(dict(checkpoint, evolution=pickle.dumps(payload))),
               "raw pickle": pickle.dumps(payload), "pickle in the settings": legacy_bytes({"settings": payload})}
    for case, data in hostile.items():
        for file_name in (NAME + ".ckpt", NAME + run_files.LEGACY_CHECKPOINT_SUFFIX):
            for stale in (NAME + ".ckpt", NAME + run_files.LEGACY_CHECKPOINT_SUFFIX):
                if os.path.exists(tmp_path / stale):
                    os.unlink(tmp_path / stale)
            completed = resume_with(tmp_path, data, log_dir, file_name)
            assert_refused_before_any_rank(completed, "old pickle format", "not read", "--fresh")
            assert not victim.exists(), (case, file_name)
    # A new start beside an old checkpoint is refused too, naming it.
    completed = run_train(QUICK + ["--generations", "4"], tmp_path, expect_status=None, timeout=60)
    assert_refused_before_any_rank(completed, run_files.LEGACY_CHECKPOINT_SUFFIX, "--resume", "--fresh")


def test_no_reader_of_train_model_or_plot_progress_imports_pickle():
    """The payload class is gone for good: no module that reads a file of log/ can unpickle (the MPI channel
    pickles messages between the ranks of one job, never a file), and no module at all unpickles a file."""
    readers = ["train.py", "model.py", "plot_progress.py", "run_files.py", "cli.py", "config.py", "es.py", "plain_state.py",
               "landscape.py", "mpi/rank.py", "mpi/launch.py"] + glob.glob(os.path.join(ROOT, "training", "*.py"))
    for module in readers:
        with open(os.path.join(ROOT, module), encoding="utf-8") as stream:
            source = stream.read()
        assert "import pickle" not in source and "allow_pickle=True" not in source and "np.load(" not in source, module
    # Anywhere outside the tests, the only unpickling is of messages between the ranks of one job.
    unpicklers = []
    for folder, directories, files in os.walk(ROOT):
        directories[:] = [name for name in directories if not name.startswith(".") and name != "tests"]
        for name in (name for name in files if name.endswith(".py")):
            with open(os.path.join(folder, name), encoding="utf-8") as stream:
                source = stream.read()
            if re.search(r"pickle\.loads?\(|Unpickler|allow_pickle=True", source):
                unpicklers.append(os.path.relpath(os.path.join(folder, name), ROOT))
    assert unpicklers == [os.path.join("mpi", "protocol.py")], unpicklers


def forged(document):
    """A checkpoint holding `document` with a checksum that matches: damage the checksum does not catch."""
    return run_files.encode_checkpoint(document)


@pytest.mark.slow
def test_every_damaged_or_foreign_checkpoint_is_refused_in_one_line(tmp_path, saved_run):
    log_dir, checkpoint, _ = saved_run
    original = (log_dir / (NAME + ".ckpt")).read_bytes()
    flipped = bytearray(original)
    flipped[len(flipped) // 2] ^= 0x01
    smaller = dict(checkpoint["evolution"], popsize=4)
    magic = run_files.CHECKPOINT_MAGIC

    def signed_text(text):  # a v3 file whose JSON is `text` and whose checksum matches
        body = text.encode()
        return magic + ("%s %d\n" % (hashlib.blake2b(body, digest_size=16).hexdigest(), len(body))).encode() + body

    arrays = '{"document":{"settings":{}},"arrays":[{"dtype":"%s","shape":%s,"offset":%d,"order":"C"}]}'
    pycma_options = copy.deepcopy(checkpoint["evolution"])
    pycma_options["optimizer"]["state"]["object"]["_es"]["object"]["opts"] = {"dict": [["signals_filename", 0]]}
    cases = {
        "one byte flipped": (bytes(flipped), "checksum"),
        "truncated": (original[:len(original) // 2], "checksum"),
        "empty": (b"", "not a checkpoint"),
        "text": (b"hello\n" * 100000, "not a checkpoint"),
        "the magic line alone": (magic, "checksum"),
        "a key missing": (forged({key: value for key, value in checkpoint.items() if key != "rows"}), "row counts"),
        "more rows than the journal": (forged(dict(checkpoint, rows={"history": 5, "evaluations": 1})),
                                       "holds 2 generation and 1 evaluation rows but the checkpoint has 5"),
        "another population": (forged(dict(checkpoint, evolution=smaller)), "population is 4"),
        "refused settings": (forged(dict(checkpoint, settings=dict(checkpoint["settings"], eval_episodes=-1))),
                             "--eval_episodes"),
        "a setting of another kind": (forged(dict(checkpoint, settings=dict(checkpoint["settings"], num_episode="1"))),
                                      "num_episode is not a int"),
        "a game that names a module": (forged(dict(checkpoint, settings=dict(checkpoint["settings"],
                                                                               game="antigravity:Fly-v0"))),
                                       "holds a run of 'antigravity:Fly-v0', not of cartpole_swingup"),
        "a list": (forged([1, 2, 3]), "not a checkpoint"),
        "10^6 nested lists": (signed_text("[" * 10**6 + "]" * 10**6), "damaged or not ours"),
        "a huge array": (signed_text(arrays % ("<f8", "[1000000000000]", 0)), "damaged or not ours"),
        "an array of objects": (signed_text(arrays % ("|O", "[1]", 0)), "damaged or not ours"),
        "an array before the start": (signed_text(arrays % ("<f8", "[1]", -8)), "damaged or not ours"),
        "pycma's options set by the file": (forged(dict(checkpoint, evolution=pycma_options)), "cannot be resumed"),
        "a string where a number was": (forged(dict(checkpoint, evolution=dict(checkpoint["evolution"],
                                                                                 generation="2"))), "generation"),
    }
    for case, (data, fragment) in cases.items():
        completed = resume_with(tmp_path, data, log_dir)
        assert_refused_before_any_rank(completed, fragment)
        assert "--fresh" in completed.stderr, case
    for special, fragment in (("fifo", "not a regular file"), ("/dev/zero", "not a regular file"),
                              ("directory", "is a directory")):
        path = tmp_path / (NAME + ".ckpt")
        os.unlink(path)
        if special == "fifo":
            os.mkfifo(path)
        elif special == "directory":
            os.mkdir(path)
        else:
            os.symlink(special, path)
        completed = run_train(QUICK + ["--resume"], tmp_path, expect_status=None, timeout=30)
        assert_refused_before_any_rank(completed, fragment)
        os.rmdir(path) if special == "directory" else os.unlink(path)
        (tmp_path / (NAME + ".ckpt")).write_bytes(original)


# Every optimizer, raw and normalised observations: first 2 generations on one layout, then resumed to 4 on
# another, against 4 generations straight on a third. CMA-ES at population 4 is under 6, where pycma mirrors.
RESUMED_CASES = [
    ("cma", 4, []), ("cma", 8, ["--obs_norm"]), ("cma", 8, ["--cma_diagonal"]),
    ("pepg", 8, []), ("pepg", 8, ["--obs_norm"]), ("ses", 20, ["--obs_norm"]), ("openes", 8, []),
    ("ga", 20, ["--obs_norm"]), ("snes", 8, ["--obs_norm"]),
]


@pytest.mark.slow
@pytest.mark.parametrize("optimizer, popsize, flags", RESUMED_CASES,
                         ids=["%s-%d%s" % (case[0], case[1], "".join(case[2])) for case in RESUMED_CASES])
@pytest.mark.slow
def test_a_resumed_run_is_the_uninterrupted_one_for_every_optimizer_and_layout(tmp_path, optimizer, popsize, flags):
    common = [GAME, "-o", optimizer, "-e", "1", "--eval_steps", "2", "--eval_episodes", "2", "-s", "1"] + flags
    layouts = [["-n", "1", "-t", str(popsize)], ["-n", "2", "-t", str(popsize // 2)],
               ["-n", str(popsize // 2), "-t", "2"] if popsize <= 8 else ["-n", "4", "-t", str(popsize // 4)]]
    run_train(common + layouts[0] + ["--generations", "4"], tmp_path / "straight")
    run_train(common + layouts[1] + ["--generations", "2"], tmp_path / "resumed")
    run_train(common + layouts[2] + ["--generations", "4", "--resume"], tmp_path / "resumed")
    name = "%s.%s.1.%d.seed1" % (GAME, optimizer, popsize)
    straight, resumed = load(tmp_path / "straight", name, ".hist.json"), load(tmp_path / "resumed", name, ".hist.json")
    assert len(straight["rows"]) == 4 and comparable(straight) == comparable(resumed)
    for suffix in (".json", ".best.json"):
        assert load(tmp_path / "straight", name, suffix)["params"] == load(tmp_path / "resumed", name, suffix)["params"]


def assert_every_file_whole(log_dir, name):
    """Each file of the run parses whole: the JSON documents, every journal line, the checkpoint (checksum too)."""
    for suffix in (".json", ".best.json", ".hist.json", ".log.json"):
        path = log_dir / (name + suffix)
        if path.exists():
            with open(path, encoding="utf-8") as stream:
                json.load(stream)
    if (log_dir / (name + ".rows.jsonl")).exists():
        for line in (log_dir / (name + ".rows.jsonl")).read_text().splitlines():
            json.loads(line)
    if (log_dir / (name + ".ckpt")).exists():
        run_files.read_checkpoint(str(log_dir / (name + ".ckpt")))


def start_detached(arguments, log_dir):
    return subprocess.Popen(train_command(arguments, log_dir), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def kill_when(process, moment):
    """SIGKILL to the whole job (launcher, mpiexec, every rank) at once, when `moment()` is true or it ends."""
    tree, looked_at = descendants(process.pid), time.monotonic()
    while process.poll() is None and not moment():
        time.sleep(0.0005)
        if time.monotonic() - looked_at > 0.05:  # the job's processes as they come (ranks, their watchers)
            tree, looked_at = descendants(process.pid), time.monotonic()
    for pid in sorted(tree, reverse=True):  # the ranks, rank 0 among them, before their launchers
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    process.wait(timeout=30)


# Kills of the kill loop: half at random moments, half aimed at a save. 6 keep the test run short; the figures in
# docs/results.md come from TRAIN_TEST_KILLS=20.
KILLS = int(os.environ.get("TRAIN_TEST_KILLS", "6"))


@pytest.mark.slow
def test_kills_at_any_moment_and_mid_save_leave_every_file_whole_and_the_run_uninterrupted(tmp_path):
    # 995 parameters under full CMA-ES: a 16 MB checkpoint, so a save takes long enough to be killed in.
    common = [GAME, "-o", "cma", "-n", "2", "-t", "4", "-e", "1", "--eval_steps", "5", "--eval_episodes", "2",
              "-s", "2", "--hidden", "142"]
    name = "%s-h142.cma.1.8.seed2" % GAME
    log_dir = tmp_path / "killed"
    log_dir.mkdir()
    random_state = random.Random(20)
    mid_save, left_over = 0, set()
    for kill in range(KILLS):  # a run with no end of its own, killed KILLS times
        resume = ["--resume"] if (log_dir / (name + ".ckpt")).exists() else []
        process = start_detached(common + ["--generations", "1000000"] + resume, log_dir)
        # Once this start has saved a generation of its own (its second new row: the first one's save is done),
        # however slow the machine, so that every start takes the run further.
        progressed = after_progress(log_dir, name, generation_rows(log_dir, name) + 2)
        if kill % 2:  # at a random moment after that
            delay_s = random_state.uniform(0.0, 1.5)
            kill_when(process, lambda: progressed(delay_s))
        else:  # while the checkpoint is being written: a temporary file of its own is there
            kill_when(process, lambda: progressed(0.0) and bool(temporary_checkpoints(log_dir, name) - left_over))
            mid_save += bool(temporary_checkpoints(log_dir, name) - left_over)
        left_over = temporary_checkpoints(log_dir, name)  # until the next start removes them
        assert process.returncode == -signal.SIGKILL, process.stderr.read()
        wait_for_the_lock(log_dir, name)
        assert_every_file_whole(log_dir, name)
    aimed = (KILLS + 1) // 2
    print("%d of the %d kills aimed at a save landed inside it" % (mid_save, aimed))  # shown by pytest -rP
    assert mid_save >= aimed / 2  # of the kills aimed at a save, these left its temporary file: they landed inside it
    saved = run_files.read_checkpoint(str(log_dir / (name + ".ckpt")))["rows"]["history"]
    assert saved >= KILLS // 2  # generations the kills let the run complete
    total = str(saved + 3)
    finished = run_train(common + ["--generations", total, "--resume"], log_dir)
    assert "completed %s generations" % total in finished.stdout
    run_train(common + ["--generations", total], tmp_path / "straight")
    assert comparable(load(log_dir, name, ".hist.json")) == comparable(load(tmp_path / "straight", name, ".hist.json"))
    for suffix in (".json", ".best.json"):
        assert load(log_dir, name, suffix)["params"] == load(tmp_path / "straight", name, suffix)["params"]
    assert not [entry.name for entry in os.scandir(log_dir) if entry.name.startswith(".tmp-")]


def generation_rows(log_dir, name):
    """How many generation rows the run's journal holds."""
    try:
        with open(log_dir / (name + ".rows.jsonl"), "rb") as stream:
            return sum(line.startswith(b'{"generation"') for line in stream)
    except FileNotFoundError:
        return 0


def after_progress(log_dir, name, rows):
    """A test `(delay_s) -> bool`: true from `delay_s` after the journal first held `rows` generation rows."""
    reached_at = []

    def progressed(delay_s):
        if not reached_at and generation_rows(log_dir, name) >= rows:
            reached_at.append(time.monotonic())
        return bool(reached_at) and time.monotonic() - reached_at[0] >= delay_s
    return progressed


def temporary_checkpoints(log_dir, name):
    """The names of the checkpoint's temporary files in `log_dir` (run_files.write_atomically's)."""
    return {entry.name for entry in os.scandir(log_dir) if entry.name.startswith(".tmp-" + name + ".ckpt")}


def wait_for_the_lock(log_dir, name, timeout_s=20):
    """Until no rank of a killed job holds the run's lock (they end with their session, within a second)."""
    import fcntl

    deadline = time.monotonic() + timeout_s
    path = log_dir / (name + ".lock")
    while path.exists():
        with open(path, "a") as stream:
            try:
                fcntl.lockf(stream, fcntl.LOCK_EX | fcntl.LOCK_NB)
                fcntl.lockf(stream, fcntl.LOCK_UN)
                return
            except OSError:
                assert time.monotonic() < deadline, "a rank of the killed job still holds the lock"
        time.sleep(0.1)


def test_a_pickle_that_runs_a_command_runs_nowhere_a_file_is_read(tmp_path, saved_run):
    """The same payload as the journal a resume reads, the parameter file model.py replays, the history
    plot_progress.py draws: each is refused in one line, and nothing runs."""
    from conftest import run_script

    log_dir, _, _ = saved_run
    victim = tmp_path / "created-by-the-file"
    payload = pickle.dumps(RunsAShellCommand(victim))
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for suffix in (".ckpt", ".json", ".hist.json", ".log.json"):
        (run_dir / (NAME + suffix)).write_bytes((log_dir / (NAME + suffix)).read_bytes())
    (run_dir / (NAME + ".rows.jsonl")).write_bytes(payload)
    resumed = run_train(QUICK + ["--resume", "--generations", "4"], run_dir, expect_status=None, timeout=60)
    assert_refused_before_any_rank(resumed, "rows")
    (tmp_path / "params.json").write_bytes(payload)
    replayed = run_script("model.py", GAME, tmp_path / "params.json", timeout=60)
    assert_one_line_usage_error(replayed)
    (run_dir / (NAME + ".rows.jsonl")).write_bytes((log_dir / (NAME + ".rows.jsonl")).read_bytes())
    (run_dir / (NAME + ".hist.json")).write_bytes(payload)
    plotted = run_script("plot_progress.py", run_dir / NAME, "-o", tmp_path / "out.png", timeout=60)
    assert_one_line_usage_error(plotted)
    assert not victim.exists()
