"""A full disk: model.py --record and plot_progress.py -o fail in one line and leave nothing behind.

The disk is a 256 KiB tmpfs mounted for the test, which needs root and a system that lets it mount;
otherwise the test is skipped and says why.
"""

import errno
import json
import os
import subprocess

import numpy as np
import pytest

import config
from conftest import ROOT, assert_one_line_usage_error, run_script

GAME = "cartpole_swingup"
TMPFS_SIZE = "256k"


@pytest.fixture
def full_disk(tmp_path):
    """A directory on a small tmpfs, filled to the last byte; unmounted at the end whatever happens."""
    if os.geteuid() != 0:
        pytest.skip("not root: mounting a small tmpfs to fill needs root")
    mount_point = tmp_path / "full"
    mount_point.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=" + TMPFS_SIZE, "tmpfs", str(mount_point)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip("mounting a tmpfs is not permitted here: " + (mounted.stderr.strip() or "mount failed"))
    try:
        filler = os.open(mount_point / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while True:
                os.write(filler, b"\0" * 4096)
        except OSError:  # ENOSPC: full
            pass
        finally:
            os.close(filler)
        yield mount_point
    finally:
        subprocess.run(["umount", str(mount_point)], capture_output=True)
        if os.path.ismount(mount_point):
            subprocess.run(["umount", "-l", str(mount_point)], capture_output=True)


def assert_failed_in_one_line(completed, directory, target):
    assert_one_line_usage_error(completed, os.strerror(errno.ENOSPC))
    assert len(completed.stderr.splitlines()) == 1, completed.stderr
    assert sorted(os.listdir(directory)) == ["filler"], "left behind: %s" % os.listdir(directory)
    assert not os.path.exists(target)


@pytest.fixture
def parameter_file(tmp_path):
    path = tmp_path / "params.json"
    count = config.GAMES[GAME].param_count
    path.write_text(json.dumps({"params": list(np.random.default_rng(1).standard_normal(count) * 0.3)}))
    return path


@pytest.mark.slow
@pytest.mark.parametrize("video", ["out.mp4", "out.gif"])
def test_model_record_on_a_full_disk(video, full_disk, parameter_file):
    target = full_disk / video
    completed = run_script("model.py", GAME, parameter_file, "--record", target, "--max_steps", "60", timeout=120)
    assert_failed_in_one_line(completed, full_disk, target)
    # With room again the same command writes the video: the failure was the disk's.
    os.unlink(full_disk / "filler")
    completed = run_script("model.py", GAME, parameter_file, "--record", target, "--max_steps", "20", timeout=120)
    assert completed.returncode == 0, completed.stderr
    assert os.listdir(full_disk) == [video]


@pytest.mark.parametrize("image", ["out.png", "out.svg"])
def test_plot_progress_output_on_a_full_disk(image, full_disk, tmp_path):
    columns = ["generation", "elapsed_s", "fitness_mean", "fitness_min", "fitness_max", "sigma"]
    rows = [[g, 2.0 * g, float(g), g - 1.0, g + 1.0, 0.1] for g in range(20)]
    (tmp_path / "run.hist.json").write_text(json.dumps({"meta": {}, "columns": columns, "rows": rows}))
    target = full_disk / image
    completed = run_script("plot_progress.py", tmp_path / "run", "-o", target, timeout=120, cwd=ROOT)
    assert_failed_in_one_line(completed, full_disk, target)
