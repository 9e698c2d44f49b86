"""run_files: temporary files never pass for finished ones, and a run removes only its own leftovers."""

import fnmatch
import os

import run_files


def test_a_half_written_file_matches_no_pattern_of_a_finished_one(tmp_path):
    paths = run_files.run_paths(str(tmp_path), "bullet_hopper-h0.pepg.1.32")
    temporaries = []
    for path in paths.values():
        handle, temporary = run_files.temporary_beside(path)
        os.close(handle)
        temporaries.append(os.path.basename(temporary))
    for name in temporaries:
        assert name.startswith(".tmp-") and name.endswith(".partial")
        for suffix in run_files.SUFFIXES.values():
            assert not fnmatch.fnmatch(name, "*" + suffix), (name, suffix)
    # Another run's leftover in the same directory stays; this run's all go.
    other = run_files.run_paths(str(tmp_path), "bullet_hopper.pepg.1.32")["history"]
    handle, other_temporary = run_files.temporary_beside(other)
    os.close(handle)
    run_files.remove_unfinished_writes(paths.values())
    assert os.listdir(tmp_path) == [os.path.basename(other_temporary)]
