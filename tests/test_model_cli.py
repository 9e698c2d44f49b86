"""The replay CLI `python model.py GAME FILE` run as a user would, in a subprocess."""

import json
import os
import signal
import subprocess
import sys
import time

import imageio.v3
import numpy as np
import PIL.Image
import pytest

import config
import model

from conftest import ROOT, assert_one_line_usage_error, default_stop_signals

MODEL_PY = os.path.join(ROOT, "model.py")


def run_cli(*args, timeout_s=60):
    return subprocess.run([sys.executable, MODEL_PY, *map(str, args)], capture_output=True,
                          text=True, timeout=timeout_s, cwd=os.path.dirname(MODEL_PY))


def write_json(path, content):
    path.write_text(json.dumps(content))
    return path


def random_params(game_name, seed=0, stdev=0.3):
    count = config.GAMES[game_name].param_count
    return list(np.random.default_rng(seed).standard_normal(count) * stdev)


@pytest.fixture
def swingup_file(tmp_path):
    return write_json(tmp_path / "swingup.json", [random_params("cartpole_swingup"), 123.0])


def test_unknown_game_lists_close_names(swingup_file):
    result = run_cli("cartpole_swingupp", swingup_file)
    assert_one_line_usage_error(result, "cartpole_swingup", "unknown game")


def test_missing_file(tmp_path):
    assert_one_line_usage_error(run_cli("cartpole_swingup", tmp_path / "nope.json"), "no such file")


def test_file_that_is_not_json(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("[1.0, 2.0,")
    assert_one_line_usage_error(run_cli("cartpole_swingup", path), "not JSON")


def test_wrong_length_names_both_lengths(tmp_path):
    path = write_json(tmp_path / "short.json", {"params": [0.1] * 100})
    assert_one_line_usage_error(run_cli("bullet_racecar", path), "100", "542", "another game")


def test_bad_episode_count_and_record_extension(swingup_file, tmp_path):
    assert_one_line_usage_error(run_cli("cartpole_swingup", swingup_file, "--episodes", "0"), "--episodes")
    assert_one_line_usage_error(run_cli("cartpole_swingup", swingup_file, "--episodes", "-3"), "--episodes")
    assert_one_line_usage_error(run_cli("cartpole_swingup", swingup_file, "--record", tmp_path / "x.avi"),
                       ".mp4", ".gif")


def test_record_where_a_directory_is_a_file(swingup_file, tmp_path):
    (tmp_path / "taken").write_text("a file, not a directory")
    assert_one_line_usage_error(run_cli("cartpole_swingup", swingup_file, "--record", tmp_path / "taken" / "x.gif"),
                       "a part of the path is a file")


def test_odd_files_give_one_line_errors_or_replay(tmp_path):
    values = random_params("cartpole_swingup")
    huge = tmp_path / "huge.json"
    huge.write_text("[" + ", ".join(["1" + "0" * 400] + ["0.0"] * (len(values) - 1)) + "]")
    assert_one_line_usage_error(run_cli("cartpole_swingup", huge), "too large")
    # A hand-edited meta block is not ours to understand, but the parameters still replay.
    for meta in ("hand-written", {"game": "cartpole_swingup"}, {"game": {"name": 3}}):
        odd = write_json(tmp_path / "odd.json", {"params": values, "meta": meta})
        result = run_cli("cartpole_swingup", odd)
        assert result.returncode == 0, result.stderr


def test_render_without_a_display_points_to_record(swingup_file, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert_one_line_usage_error(run_cli("cartpole_swingup", swingup_file, "--render"), "needs a display", "--record")


def test_estool_shaped_file_replays_and_matches_simulate(swingup_file):
    result = run_cli("cartpole_swingup", swingup_file, "--seed", "4")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("episode 0: reward ")
    game = config.GAMES["cartpole_swingup"]
    params, info = model.load_params(str(swingup_file), game)
    assert info["score"] == 123.0
    policy = model.make_model(game)
    policy.set_model_params(params)
    rewards, steps = model.simulate(policy, model.make_env(game), seed=4, train_mode=False)
    assert lines[0] == f"episode 0: reward {rewards[0]:.4f} steps {steps[0]}"


@pytest.mark.slow
def test_our_shape_with_several_episodes_prints_statistics(tmp_path):
    path = write_json(tmp_path / "ours.json", {"params": random_params("bullet_racecar", stdev=0.1),
                                               "score": -100.0, "game": "bullet_racecar"})
    result = run_cli("bullet_racecar", path, "--episodes", "3", "--stochastic")
    assert result.returncode == 0, result.stderr
    assert "argv[0]" not in result.stdout
    lines = result.stdout.strip().splitlines()
    assert [line.split(":")[0] for line in lines[:3]] == ["episode 0", "episode 1", "episode 2"]
    summary = lines[3]
    for word in ("mean", "std", "min", "max", "3 episodes", "stochastic"):
        assert word in summary
    rewards = [float(line.split()[3]) for line in lines[:3]]
    assert f"mean {np.mean(rewards):.4f}" in summary


def test_record_gif_of_cartpole_swingup(swingup_file, tmp_path):
    out = tmp_path / "videos" / "swingup.gif"
    result = run_cli("cartpole_swingup", swingup_file, "--record", out, "--max_steps", "40")
    assert result.returncode == 0, result.stderr
    frames = imageio.v3.imread(out)
    # 41 frames rendered at 100 fps, every second one kept (GIF plays at most 50 fps); Pillow
    # may merge identical consecutive frames.
    assert 1 < frames.shape[0] <= 21
    assert PIL.Image.open(out).info["duration"] == 20
    assert frames.std() > 1.0
    assert not np.array_equal(frames[0], frames[-1])
    assert os.listdir(out.parent) == ["swingup.gif"]  # the temporary file was renamed into place


def test_record_gif_of_bullet_racecar(tmp_path):
    path = write_json(tmp_path / "racecar.json", random_params("bullet_racecar", stdev=0.1))
    out = tmp_path / "racecar.gif"
    result = run_cli("bullet_racecar", path, "--record", out, "--max_steps", "4")
    assert result.returncode == 0, result.stderr
    assert "argv[0]" not in result.stdout
    frames = imageio.v3.imread(out)
    assert 1 < frames.shape[0] <= 5
    assert frames.std() > 1.0
    red, green, blue = (frames[..., channel].astype(int) for channel in range(3))
    car = (blue > red + 50) & (blue > green + 50)  # the blue MIT racecar
    ball = (abs(red - green) < 12) & (abs(green - blue) < 12) & (green < 60)  # the ball's black squares
    assert (car.sum(axis=(1, 2)) > 20).all(), "the car is not in every frame"
    assert (ball.sum(axis=(1, 2)) > 50).all(), "the ball is not in every frame"


def test_record_mp4_of_bullet_ant(tmp_path):
    path = write_json(tmp_path / "ant.json", random_params("bullet_ant", stdev=0.1))
    out = tmp_path / "ant.mp4"
    result = run_cli("bullet_ant", path, "--record", out, "--max_steps", "8")
    assert result.returncode == 0, result.stderr
    frames = imageio.v3.imread(out, plugin="FFMPEG")
    assert frames.shape[0] == 9 and frames.shape[-1] == 3
    assert frames.std() > 1.0


@pytest.mark.slow
def test_record_mp4(swingup_file, tmp_path):
    out = tmp_path / "swingup.mp4"
    result = run_cli("cartpole_swingup", swingup_file, "--record", out, "--max_steps", "20")
    assert result.returncode == 0, result.stderr
    frames = imageio.v3.imread(out, plugin="FFMPEG")
    assert frames.shape[0] == 21
    assert frames.std() > 1.0


def test_load_params_shapes_and_values(tmp_path):
    game = config.GAMES["cartpole_swingup"]
    values = random_params("cartpole_swingup")
    for content in ([values, 1.5], values, {"params": values, "score": 2.0}):
        params, _ = model.load_params(str(write_json(tmp_path / "p.json", content)), game)
        np.testing.assert_array_equal(params, values)
    for content, fragment in (
        ({"best": values}, "params"),
        ("just a string", "str"),
        ([values, 1.0, 2.0], "flat list"),
        ({"params": values[:-1] + [float("nan")]}, "NaN"),
    ):
        with pytest.raises(model.ParamFileError, match=fragment):
            model.load_params(str(write_json(tmp_path / "p.json", content)), game)


def _wait_for_temporary(directory, process, timeout_s=60):
    """Block until the recording's temporary file exists beside its target: the replay is under way."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(name.startswith(".tmp-") for name in os.listdir(directory)):
            return
        assert process.poll() is None, process.communicate()
        time.sleep(0.02)
    raise AssertionError("no recording started within %d s" % timeout_s)


@pytest.mark.parametrize("signum, video", [(signal.SIGINT, "out.mp4"), (signal.SIGTERM, "out.gif")])
def test_a_stop_signal_mid_replay_ends_with_one_line_and_no_file(signum, video, tmp_path):
    out_dir = tmp_path / "videos"
    out_dir.mkdir()
    process = subprocess.Popen([sys.executable, MODEL_PY, "bullet_racecar",
                                os.path.join(ROOT, "zoo", "bullet_racecar.cma.1.32.best.json"),
                                "--episodes", "50", "--record", out_dir / video],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=default_stop_signals)
    try:
        _wait_for_temporary(out_dir, process)
        time.sleep(0.3)
        process.send_signal(signum)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 128 + signum, stdout + stderr
    assert stderr == "stopped: interrupted by %s\n" % signal.Signals(signum).name, stderr
    assert stdout == ""
    assert os.listdir(out_dir) == []  # neither the video nor its temporary


def test_a_stop_signal_during_the_imports_ends_with_one_line(swingup_file):
    process = subprocess.Popen([sys.executable, MODEL_PY, "cartpole_swingup", swingup_file], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=default_stop_signals)
    time.sleep(0.4)  # past the interpreter's start, inside the imports of numpy and gymnasium
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=30)
    # A slow machine may still be importing, a fast one replaying: one line either way.
    # -SIGINT, silently: it had finished and was in the interpreter's shutdown, which restores the default action.
    assert (process.returncode, stderr) in ((130, "stopped: interrupted by SIGINT\n"), (0, ""), (-signal.SIGINT, "")), \
        stderr


def test_huge_parameters_say_the_actions_overflow_in_one_line(tmp_path):
    path = write_json(tmp_path / "huge.json", {"params": [1e308] * config.GAMES["bullet_walker"].param_count})
    assert_one_line_usage_error(run_cli("bullet_walker", path), "not finite", "overflow")


@pytest.mark.parametrize("flag, value", [("--episodes", 10**12), ("--episodes", 100_001), ("--seed", -1),
                                         ("--seed", 2**64), ("--max_steps", 0), ("--max_steps", 10**12),
                                         ("--max_steps", -2), ("--episodes", "--")])
def test_numbers_out_of_range_name_the_range(flag, value, swingup_file):
    result = run_cli("cartpole_swingup", swingup_file, "%s=%s" % (flag, value))
    assert_one_line_usage_error(result, flag)


def test_a_recording_that_fails_midway_leaves_nothing(tmp_path):
    """NaN actions mid-recording: the error is one line, and the temporary video is gone."""
    path = write_json(tmp_path / "p.json", {"params": random_params("cartpole_swingup"),
                                            "observation_normalization": {"mean": [0.0] * 5, "std": [1e-320] * 5}})
    out = tmp_path / "out.mp4"
    assert_one_line_usage_error(run_cli("cartpole_swingup", path, "--record", out), "not finite")
    assert sorted(os.listdir(tmp_path)) == ["p.json"]
