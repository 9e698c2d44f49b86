"""The rest of a run's files: the journal, the lock, the run name, --fresh's aside directory and the refusals'
length. Every bad input is refused in one line, and nothing outside log/ is ever touched."""

import json
import os
import shutil
import signal
import time

import pytest

import run_files
from conftest import ROOT, assert_one_line_usage_error, run_script, run_train, start_train
import training.checks

GAME = "cartpole_swingup"
SMALL = [GAME, "-o", "pepg", "-n", "1", "-t", "4", "--eval_episodes", "2"]
NAME = "cartpole_swingup.pepg.1.4"
FEW_KB = 5000  # the longest stderr a refusal may have: LINE_LIMIT and the line's own words


def path_of(log_dir, suffix):
    return os.path.join(str(log_dir), NAME + suffix)


def assert_refused(completed, *fragments):
    """conftest's one-line check, and nothing else on stderr either."""
    assert_one_line_usage_error(completed, *fragments)
    assert len(completed.stderr.splitlines()) == 1, completed.stderr


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    """A finished 2-generation run, evaluated after each generation: its log dir."""
    log_dir = tmp_path_factory.mktemp("saved")
    run_train(SMALL + ["--generations", "2", "--eval_steps", "1"], log_dir)
    return log_dir


def copy_run(saved_dir, log_dir):
    """The saved run's files (not its lock) in `log_dir`."""
    os.makedirs(log_dir, exist_ok=True)
    for name in os.listdir(saved_dir):
        if name.startswith(NAME) and not name.endswith(run_files.LOCK_SUFFIX):
            shutil.copy(os.path.join(saved_dir, name), os.path.join(log_dir, name))
    return log_dir


def run_files_in(log_dir):
    """{name: bytes} of the regular files in `log_dir` but the lock (which any start makes)."""
    return {name: open(os.path.join(log_dir, name), "rb").read() for name in os.listdir(log_dir)
            if not os.path.islink(os.path.join(log_dir, name)) and os.path.isfile(os.path.join(log_dir, name))
            and not name.endswith(run_files.LOCK_SUFFIX)}


def outside_file(tmp_path, text="not the run's\n"):
    """A file outside any log dir, which no run may write, move or delete."""
    path = tmp_path / "outside" / "precious.txt"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    return path


# ---- 1. the journal goes through the guarded reader


def plant_journal(journal, case, tmp_path):
    """Put the bad journal `case` at `journal`; the fragment its refusal holds."""
    os.unlink(journal)
    if case == "fifo":
        os.mkfifo(journal)
        return "FIFO"
    if case == "/dev/zero":
        os.symlink("/dev/zero", journal)
        return "character device"
    if case == "directory":
        os.mkdir(journal)
        return "is a directory"
    if case == "over the limit":
        with open(journal, "wb") as stream:
            stream.truncate(run_files.JOURNAL_MAX_BYTES + 1)  # sparse: no disk used
        return "over the"
    with open(journal, "wb") as stream:  # "deep nesting": no row is read past it
        stream.write(b"[" * 10**6 + b"\n")
    return "holds 0 generation and 0 evaluation rows"


@pytest.mark.slow
@pytest.mark.parametrize("case", ["fifo", "/dev/zero", "directory", "over the limit", "deep nesting"])
def test_a_journal_that_is_no_sane_file_is_refused_in_one_line_by_resume_and_plot_progress(case, saved_run,
                                                                                        tmp_path):
    log_dir = copy_run(saved_run, tmp_path / "log")
    fragment = plant_journal(path_of(log_dir, ".rows.jsonl"), case, tmp_path)
    resumed = run_train(SMALL + ["--resume", "--generations", "3"], log_dir, expect_status=None, timeout=60)
    assert_refused(resumed, fragment, NAME + ".rows.jsonl")
    assert "--fresh" in resumed.stderr and "ranks per host" not in resumed.stdout  # refused before mpiexec
    plotted = run_script("plot_progress.py", os.path.join(log_dir, NAME), "-o", tmp_path / "p.png", timeout=60)
    if case == "deep nesting":  # a journal with no row: the tables are all there is
        assert plotted.returncode == 0 and plotted.stderr == "", plotted.stderr
    else:
        assert_refused(plotted, fragment)
        assert not (tmp_path / "p.png").exists()


# ---- 2. rows are appended through one descriptor, never through a link put at the path


@pytest.mark.slow
def test_a_link_put_at_the_journal_during_a_run_is_never_written_through(saved_run, tmp_path):
    log_dir = tmp_path / "log"
    target = outside_file(tmp_path, "")
    process = start_train(SMALL + ["-e", "20", "--generations", "5", "--logger", "csv"], log_dir,
                          start_new_session=True)
    try:
        for line in process.stdout:
            if line.startswith("gen    0"):
                break
        for suffix in (".rows.jsonl", ".hist.csv"):  # swapped for a link, as a rename does it: atomically
            os.symlink(target, path_of(log_dir, suffix) + ".link")
            os.replace(path_of(log_dir, suffix) + ".link", path_of(log_dir, suffix))
        stdout, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 0, stdout + stderr
    assert "completed 5 generations" in stdout
    assert target.read_text() == "" and os.path.islink(path_of(log_dir, ".rows.jsonl"))


# ---- 3. the lock is opened without following a link


@pytest.mark.parametrize("case", ["link", "dangling link", "fifo", "directory"])
def test_a_lock_path_that_is_not_a_plain_file_is_refused_and_what_it_points_to_untouched(case, tmp_path):
    log_dir = tmp_path / "log"
    log_dir.mkdir()
    lock = path_of(log_dir, ".lock")
    target = outside_file(tmp_path)
    if case == "link":
        os.symlink(target, lock)
        fragment = "symbolic link"
    elif case == "dangling link":
        target.unlink()
        os.symlink(target, lock)
        fragment = "symbolic link"
    elif case == "fifo":
        os.mkfifo(lock)
        fragment = "FIFO"
    else:
        os.mkdir(lock)
        fragment = "directory"
    completed = run_train(SMALL + ["--generations", "1"], log_dir, expect_status=None, timeout=60)
    assert_refused(completed, fragment, NAME + ".lock", "remove it")
    assert "ranks per host" not in completed.stdout
    assert sorted(os.listdir(log_dir)) == [NAME + ".lock"]
    if case == "link":
        assert target.read_text() == "not the run's\n"
    if case == "dangling link":
        assert not target.exists()


# ---- 4. a run name never ends like another run's file


@pytest.mark.slow
def test_run_names_ending_like_a_run_file_are_refused_and_leave_the_run_alone(tmp_path):
    endings = training.checks.reserved_run_name_endings()
    checkpoint_ending = "." + run_files.SUFFIXES["checkpoint"].split(".")[1]  # whatever the checkpoint is called
    assert {".json", ".best", ".hist", ".log", ".rows", ".lock", ".replaced", checkpoint_ending} <= set(endings)
    log_dir = tmp_path / "log"
    run_train(SMALL + ["--generations", "1", "--run_name", "R"], log_dir)
    before = run_files_in(log_dir)
    for ending in endings:
        completed = run_train(SMALL + ["--generations", "1", "--run_name", "R" + ending], log_dir, expect_status=None,
                              timeout=60)
        assert_refused(completed, "--run_name R" + ending, "ends in " + ending, "R" + endings[ending])
        assert run_files_in(log_dir) == before, ending
    # A name that merely holds such a part, not at its end, is a name like any other.
    completed = run_train(SMALL + ["--generations", "1", "--run_name", "R.best-of-3"], log_dir)
    assert os.path.exists(log_dir / "R.best-of-3.hist.json")


# ---- 5. --fresh and an aside path that is not a directory


@pytest.mark.parametrize("case", ["link to a directory", "dangling link", "regular file"])
def test_fresh_refuses_an_aside_path_that_is_not_a_directory_and_moves_nothing(case, saved_run, tmp_path):
    log_dir = copy_run(saved_run, tmp_path / "log")
    aside = path_of(log_dir, ".replaced")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious.txt").write_text("not the run's\n")
    if case == "link to a directory":
        os.symlink(outside, aside)
        fragment = "symbolic link"
    elif case == "dangling link":
        os.symlink(tmp_path / "nowhere", aside)
        fragment = "symbolic link"
    else:
        with open(aside, "w") as stream:
            stream.write("a file\n")
        fragment = "regular file"
    before = run_files_in(log_dir)
    completed = run_train(SMALL + ["--generations", "3", "--fresh"], log_dir, expect_status=None, timeout=60)
    assert_refused(completed, fragment, NAME + ".replaced")
    assert "ranks per host" not in completed.stdout  # refused in the launcher's checks, before any rank
    assert os.listdir(outside) == ["precious.txt"] and (outside / "precious.txt").read_text() == "not the run's\n"
    assert run_files_in(log_dir) == before


@pytest.mark.slow
def test_fresh_stopped_before_its_first_generation_puts_the_old_journal_back(tmp_path):
    slow = SMALL + ["-e", "100"]  # a generation of a few seconds
    slow_name = "cartpole_swingup.pepg.100.4"
    log_dir = tmp_path / "log"
    run_train(slow + ["--generations", "1"], log_dir)
    journal = log_dir / (slow_name + ".rows.jsonl")
    old_journal = journal.read_bytes()
    process = start_train(slow + ["--generations", "1", "--fresh"], log_dir, start_new_session=True)
    try:
        for line in process.stdout:
            if line.startswith("--fresh: the old run's files are in"):
                break
        time.sleep(0.5)  # the new run has rewritten the journal, empty
        os.kill(process.pid, signal.SIGINT)
        stdout, _ = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    if "back in" not in stdout:
        pytest.skip("the new run's generation finished before the stop")
    assert journal.read_bytes() == old_journal
    resumed = run_train(slow + ["--generations", "2", "--resume"], log_dir)
    assert "resuming %s after generation 0" % slow_name in resumed.stdout


# ---- 6. a refusal quotes at most a few hundred characters


def assert_short_refusal(completed, *fragments):
    assert_refused(completed, *fragments)
    assert len(completed.stderr) < FEW_KB, len(completed.stderr)


@pytest.mark.slow
def test_huge_command_line_values_are_refused_in_a_short_line(tmp_path):
    huge = "9" * 100_000  # an argument may be 128 kB
    log_dir = tmp_path / "log"
    for arguments, fragment in (([GAME, "-n", huge], "invalid int value"),
                                ([GAME, "--hidden", "1," * 50_000], "layer sizes"),
                                ([GAME, "--run_name", "r" * 100_000], "expected a name"),
                                (["x" * 100_000], "unknown game"),
                                ([GAME, "--logger", "x" * 100_000], "unknown logger")):
        assert_short_refusal(run_train(arguments, log_dir, expect_status=None, timeout=60), fragment)
    completed = run_script("train.py", GAME, "--log_dir", str(tmp_path / ("d" * 100_000)), timeout=60)
    assert_short_refusal(completed, "--log_dir")
    completed = run_script("plot_progress.py", "r" * 100_000, timeout=60)
    assert_short_refusal(completed, "no run")
    completed = run_script("plot_progress.py", str(tmp_path), "--dpi", huge, timeout=60)
    assert_short_refusal(completed, "dots per inch")
    completed = run_script("model.py", GAME, tmp_path / "p.json", "--episodes", "9" * 4000, timeout=60)
    assert_short_refusal(completed, "--episodes")


def test_a_huge_damaged_file_is_refused_in_a_short_line(saved_run, tmp_path):
    log_dir = copy_run(saved_run, tmp_path / "log")
    checkpoint_path = path_of(log_dir, run_files.SUFFIXES["checkpoint"])
    checkpoint = run_files.read_checkpoint(checkpoint_path)
    huge = "x" * 1_000_000
    for setting, value, fragment in (("chosen_run_name", huge, "--run_name"), ("game", huge, "x" * 100),
                                     ("eval_episodes", [huge] * 4, "eval_episodes"),
                                     ("num_episode", 10**4000, "num_episode")):
        damaged = dict(checkpoint, settings=dict(checkpoint["settings"], **{setting: value}))
        try:
            run_files.write_checkpoint(checkpoint_path, damaged)
        except (TypeError, ValueError) as error:  # a value the checkpoint format cannot hold at all
            pytest.fail("cannot write the damaged checkpoint (%s): the format changed?" % error)
        completed = run_train(SMALL + ["--resume", "--generations", "3"], log_dir, expect_status=None, timeout=60)
        assert_short_refusal(completed, fragment, "--fresh")
    parameters = {"params": [0.0] * 71, "network": {"hidden": [], "activation": huge}}
    (tmp_path / "p.json").write_text(json.dumps(parameters))
    assert_short_refusal(run_script("model.py", GAME, tmp_path / "p.json", timeout=60), "activation")


# ---- 7. plot_progress and the notebook show every generation the journal holds


def truncated_tables(saved_dir, log_dir):
    """A copy of the saved run whose .hist.json holds its first row only and .log.json none, as after a kill."""
    copy_run(saved_dir, log_dir)
    for suffix, kept in ((".hist.json", 1), (".log.json", 0)):
        with open(path_of(log_dir, suffix)) as stream:
            table = json.load(stream)
        table["rows"] = table["rows"][:kept]
        with open(path_of(log_dir, suffix), "w") as stream:
            json.dump(table, stream)
    with open(path_of(log_dir, ".rows.jsonl")) as stream:
        rows = [json.loads(line) for line in stream]
    return ([row["generation"]["generation"] for row in rows if "generation" in row],
            [row["evaluation"]["eval_score"] for row in rows if "evaluation" in row])


@pytest.mark.slow
def test_plot_progress_takes_the_rows_a_lagging_hist_json_lacks_from_the_journal(saved_run, tmp_path):
    import plot_progress

    log_dir = tmp_path / "log"
    generations, scores = truncated_tables(saved_run, log_dir)
    assert generations == [0, 1] and scores
    run = plot_progress.load_run(plot_progress.find_run(os.path.join(log_dir, NAME)))
    assert list(run.history["generation"]) == generations
    assert list(run.evaluations["eval_score"]) == scores and run.meta["run"] == NAME
    plotted = run_script("plot_progress.py", os.path.join(log_dir, NAME), "-o", tmp_path / "p.png", timeout=60)
    assert plotted.returncode == 0, plotted.stderr
    assert "%-22s %d" % ("generations", 2) in plotted.stdout
    assert "%-22s %d" % ("evaluations", len(scores)) in plotted.stdout
    # A damaged row in the journal is refused in one line, naming it.
    with open(path_of(log_dir, ".rows.jsonl"), "a") as stream:
        stream.write(json.dumps({"generation": {"generation": "two", "elapsed_s": 1.0}}) + "\n")
    assert_refused(run_script("plot_progress.py", os.path.join(log_dir, NAME), "-o", tmp_path / "q.png", timeout=60),
                   NAME + ".rows.jsonl", "not a number")


@pytest.mark.slow
def test_the_notebook_shows_every_generation_the_journal_holds(saved_run, tmp_path, monkeypatch):
    nbclient = pytest.importorskip("nbclient")
    nbformat = pytest.importorskip("nbformat")
    import sys

    generations, _ = truncated_tables(saved_run, tmp_path / "log")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")])))
    monkeypatch.setenv("JUPYTER_PATH", os.path.join(sys.prefix, "share", "jupyter"))
    notebook = nbformat.read(os.path.join(ROOT, "plot_training_progress.ipynb"), as_version=4)
    nbclient.NotebookClient(notebook, timeout=120, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    printed = "".join(output.get("text", "") for cell in notebook.cells if cell.cell_type == "code"
                      for output in cell.outputs if output.output_type == "stream")
    assert "%-22s %d" % ("generations", len(generations)) in printed, printed
