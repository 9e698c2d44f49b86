"""plot_progress.py and plot_training_progress.ipynb on the files of a real (short) training run."""

import base64
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time

import nbclient
import nbformat
import pytest

import plot_progress
from conftest import ROOT, default_stop_signals

NOTEBOOK = os.path.join(ROOT, "plot_training_progress.ipynb")
RUN_NAME = "cartpole_swingup.cma.1.8"
GENERATIONS = 4
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A directory holding log/ with one real run of GENERATIONS generations."""
    directory = tmp_path_factory.mktemp("progress")
    command = [sys.executable, os.path.join(ROOT, "train.py"), "cartpole_swingup", "-o", "cma", "-n", "2", "-t", "4",
               "--generations", str(GENERATIONS), "--eval_steps", "2", "--eval_episodes", "2",
               "--log_dir", str(directory / "log"), "--fresh"]
    completed = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    return directory


PNG_END = b"IEND\xaeB`\x82"  # the last chunk of every PNG, with its CRC


def png_size(data):
    """(width, height) of PNG bytes; fails unless they are a PNG."""
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR", data[:16]
    return struct.unpack(">II", data[16:24])


def run_cli(args, cwd):
    return subprocess.run([sys.executable, os.path.join(ROOT, "plot_progress.py")] + list(args),
                          cwd=cwd, capture_output=True, text=True, timeout=60)


def test_notebook_draws_the_newest_run(workspace, monkeypatch):
    # The kernel runs in the workspace (LOG_DIR = "log" is its log/) and imports plot_progress from ROOT.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")])))
    # This interpreter's kernelspec first, so a user's own "python3" kernel cannot shadow it.
    monkeypatch.setenv("JUPYTER_PATH", os.path.join(sys.prefix, "share", "jupyter"))
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(workspace)}})
    client.execute()
    outputs = [output for cell in notebook.cells if cell.cell_type == "code" for output in cell.outputs]
    printed = "".join(output.get("text", "") for output in outputs if output.output_type == "stream")
    assert RUN_NAME in printed and "generations            %d" % GENERATIONS in printed, printed
    images = [base64.b64decode(output.data["image/png"]) for output in outputs if "image/png" in output.get("data", {})]
    assert len(images) == 1
    width, height = png_size(images[0])
    assert width >= 600 and height >= 400 and len(images[0]) > 20_000, (width, height, len(images[0]))


def test_committed_notebook_has_no_outputs():
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(notebook)
    for cell in notebook.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, cell.source


@pytest.mark.slow
def test_cli_writes_the_figure(workspace, tmp_path):
    output = tmp_path / "p.png"
    completed = run_cli([str(workspace / "log"), "-o", str(output)], cwd=tmp_path)
    assert completed.returncode == 0, completed.stderr
    assert "wrote %s" % output in completed.stdout and RUN_NAME in completed.stdout
    assert png_size(output.read_bytes()) == (1200, 800)
    # Without arguments: the newest run in ./log, written as RUN.progress.png in the current directory.
    completed = run_cli([], cwd=workspace)
    assert completed.returncode == 0, completed.stderr
    assert png_size((workspace / (RUN_NAME + ".progress.png")).read_bytes()) == (1200, 800)


@pytest.mark.parametrize("case", ["empty directory", "missing run", "not a run file", "torn history"])
def test_cli_reports_a_bad_run_in_one_line(case, workspace, tmp_path):
    if case == "empty directory":
        target, expected = tmp_path, "no runs in"
    elif case == "missing run":
        target, expected = workspace / "log" / "bullet_racecar.cma.1.32", "no run"
    elif case == "not a run file":
        target, expected = tmp_path / "notes.txt", "is not a run file"
        target.write_text("hello\n")
    else:
        target, expected = tmp_path / ("torn" + ".hist.json"), "is not JSON"
        target.write_text('{"meta": {}, "columns": ["generation"')
    completed = run_cli([str(target), "-o", str(tmp_path / "p.png")], cwd=tmp_path)
    assert completed.returncode == 2
    assert completed.stderr.startswith("error: ") and expected in completed.stderr, completed.stderr
    assert completed.stderr.count("\n") == 1 and "Traceback" not in completed.stderr
    assert not (tmp_path / "p.png").exists()


def test_find_run_accepts_a_prefix_any_run_file_a_name_or_a_directory(workspace, monkeypatch):
    log_dir = str(workspace / "log")
    prefix = os.path.join(log_dir, RUN_NAME)
    for suffix in ("", ".hist.json", ".log.json", ".json", ".best.json", ".ckpt"):
        assert plot_progress.find_run(prefix + suffix) == prefix, suffix
    assert plot_progress.find_run(log_dir) == prefix
    assert plot_progress.find_run(RUN_NAME, log_dir) == prefix
    monkeypatch.chdir(workspace)
    assert plot_progress.find_run() == os.path.join("log", RUN_NAME)
    # A second run whose history was written later becomes the newest.
    other = os.path.join(log_dir, "cartpole_swingup.pepg.1.8")
    shutil.copy(prefix + ".hist.json", other + ".hist.json")
    later_s = time.time() + 10
    os.utime(other + ".hist.json", (later_s, later_s))
    try:
        assert plot_progress.find_run(log_dir) == other
    finally:
        os.unlink(other + ".hist.json")


def test_summary_matches_the_run_files(workspace):
    run = plot_progress.load_run(os.path.join(str(workspace / "log"), RUN_NAME))
    figures = plot_progress.summary(run)
    assert run.name == RUN_NAME and figures["generations"] == GENERATIONS
    # --eval_steps 2: the mean is evaluated after generations 1 and 3.
    assert list(run.evaluations["generation"]) == [1, 3] and figures["evaluations"] == 2
    assert figures["best_eval_score"] == max(run.evaluations["eval_score"])
    assert figures["final_eval_score"] == run.evaluations["eval_score"][-1]
    assert figures["wall_time_min"] == pytest.approx(run.history["elapsed_s"][-1] / 60)


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [0.3, 0.7, 1.1, 1.5, 1.9])
def test_cli_stopped_at_any_moment_ends_in_one_line_and_leaves_no_partial_image(delay_s, tmp_path):
    """SIGINT while importing, reading, drawing or writing: status 130 and one line, or the whole image.

    A stop that comes after the image is renamed into place (while the summary prints) still ends
    in status 130, with the whole image there: what must never be left is a part of one.
    """
    columns = list(plot_progress.HISTORY_COLUMNS)
    (tmp_path / "run.hist.json").write_text(json.dumps(
        {"meta": {}, "columns": columns, "rows": [[g, 1.0 + g, g, g - 1, g + 1, 0.1] for g in range(50)]}))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    process = subprocess.Popen([sys.executable, os.path.join(ROOT, "plot_progress.py"), str(tmp_path / "run"),
                                "-o", str(out_dir / "p.png"), "--dpi", "300"],
                               cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=default_stop_signals)
    time.sleep(delay_s)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    if process.returncode in (0, -signal.SIGINT):  # it finished first (-SIGINT: in the interpreter's shutdown)
        assert stderr == "" and os.listdir(out_dir) == ["p.png"]
    else:
        assert process.returncode == 130 and stderr == "stopped: interrupted by SIGINT\n", stderr
        assert os.listdir(out_dir) in ([], ["p.png"])
    if os.listdir(out_dir):
        image = (out_dir / "p.png").read_bytes()
        assert png_size(image) == (3600, 2400) and image.endswith(PNG_END), image[-12:]


def test_cli_bounds_dpi_and_says_so(tmp_path):
    for dpi in ("0", "9", "1001", "100000"):
        completed = run_cli([str(tmp_path / "run"), "--dpi", dpi], cwd=tmp_path)
        assert completed.returncode == 2 and "Traceback" not in completed.stderr
        assert completed.stderr.startswith("error: ") and "10 to 1000" in completed.stderr, completed.stderr
        assert completed.stderr.count("\n") == 1
