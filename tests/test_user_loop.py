"""The user's loop end to end: a best file after every stop, runs watched live, studies in one log dir."""

import csv
import os
import signal
import subprocess

import pytest

from conftest import MPIRUN_ONE_RANK, ROOT, comparable, load, run_script, run_train, train_command

# The design card's command, under `mpirun`, through the racecar's recipe (-e 4, --init_gain 0.5); training episodes
# capped at 5 of their 21 actions, so that a generation costs what one episode a candidate did.
CARD_COMMAND = ["bullet_racecar", "-o", "cma", "-n", "8", "-t", "4", "--train_max_steps", "5"]
RACECAR_RUN = "bullet_racecar.cma.4.32"
SWINGUP = ["cartpole_swingup", "-n", "2", "-t", "4", "-e", "1", "--sigma_init", "0.5"]


def replay(game, path):
    completed = run_script("model.py", game, path, "--episodes", "2", timeout=120)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    return completed.stdout


def rows_by_name(document):
    return [dict(zip(document["columns"], row)) for row in document["rows"]]


def start_and_wait_for(arguments, log_dir, line_start, launcher=()):
    """train.py started in the background, once a line of its output starts with `line_start`."""
    process = subprocess.Popen(train_command(arguments, log_dir, launcher), cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    seen = []
    for line in process.stdout:
        seen.append(line)
        if line.startswith(line_start):
            return process, seen
    process.wait(timeout=30)
    raise AssertionError("no line starting %r:\n%s%s" % (line_start, "".join(seen), process.stderr.read()))


@pytest.mark.slow
def test_the_card_command_stopped_by_its_count_or_by_sigint_leaves_a_best_file_and_resumes_as_if_not_stopped(tmp_path):
    """The design card's command under `mpirun -np 1`, two generations: the stop evaluates the mean it stopped with
    and the best file replays. The same command started bare and stopped by a Ctrl-C after its first generation
    does the same, and resumed to two generations on another layout of its population it is that run."""
    straight = tmp_path / "straight"
    completed = run_train(CARD_COMMAND + ["--generations", "2", "--eval_episodes", "4"], straight, MPIRUN_ONE_RANK,
                          timeout=300)
    assert "evaluated the mean once more at the stop" in completed.stdout
    best = load(straight, RACECAR_RUN, ".best.json")
    evaluations = rows_by_name(load(straight, RACECAR_RUN, ".log.json"))
    assert [(row["generation"], row["at_stop"], row["episodes"]) for row in evaluations] == [(2, True, 4)]
    assert best["generation"] == 2 and best["score"] == evaluations[0]["eval_score"]
    # The stop evaluates the mean the run stopped with: the one the current file holds.
    assert best["params"] == load(straight, RACECAR_RUN, ".json")["params"]
    assert "episode 1: reward" in replay("bullet_racecar", straight / (RACECAR_RUN + ".best.json"))

    stopped = tmp_path / "stopped"
    process, _ = start_and_wait_for(CARD_COMMAND + ["--eval_episodes", "4"], stopped, "gen    0")
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 0, stdout + stderr
    assert "evaluated the mean once more at the stop" in stdout and "Traceback" not in stderr
    generations = len(load(stopped, RACECAR_RUN, ".hist.json")["rows"])
    assert load(stopped, RACECAR_RUN, ".best.json")["generation"] == generations
    assert "episode 1: reward" in replay("bullet_racecar", stopped / (RACECAR_RUN + ".best.json"))
    # The stop's evaluation is the run's record, not its state: continuing equals never stopping.
    total = max(2, generations + 1)
    print("stopped after %d generations" % generations)  # shown by pytest -rP
    if total > 2:  # the Ctrl-C came after a second generation had been given out: a longer straight run
        straight = tmp_path / "longer"
        run_train(CARD_COMMAND + ["--eval_episodes", "4", "--generations", str(total)], straight, timeout=300)
    relaid = list(CARD_COMMAND)
    relaid[relaid.index("-n") + 1], relaid[relaid.index("-t") + 1] = "4", "8"  # the same population on other ranks
    run_train(relaid + ["--eval_episodes", "4", "--generations", str(total), "--resume"], stopped, timeout=300)
    assert comparable(load(stopped, RACECAR_RUN, ".hist.json")) == comparable(load(straight, RACECAR_RUN, ".hist.json"))
    assert load(stopped, RACECAR_RUN, ".json")["params"] == load(straight, RACECAR_RUN, ".json")["params"]


@pytest.mark.slow
def test_a_second_sigint_skips_the_evaluation_at_the_stop(tmp_path):
    process, _ = start_and_wait_for(SWINGUP + ["--eval_episodes", "100000"], tmp_path, "gen    0")
    process.send_signal(signal.SIGINT)
    for line in process.stdout:
        if line.startswith("evaluating the mean"):
            break
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=30)
    assert process.returncode == 0, stdout + stderr
    assert "skipped the evaluation at the stop" in stdout and "stopped: interrupted" in stdout
    assert not os.path.exists(tmp_path / "cartpole_swingup.cma.1.8.best.json")


def read_csv(path):
    with open(path, newline="") as stream:
        rows = list(csv.reader(stream))
    return rows[0], [[None if cell == "" else float(cell) if cell not in ("True", "False") else cell == "True"
                      for cell in row] for row in rows[1:]]


def tensorboard_scalars(directory):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(directory))
    accumulator.Reload()
    return {tag: [(event.step, event.value) for event in accumulator.Scalars(tag)]
            for tag in accumulator.Tags()["scalars"]}


@pytest.mark.slow
def test_loggers_write_a_csv_equal_to_the_history_and_tensorboard_events_its_reader_reads(tmp_path):
    arguments = SWINGUP + ["--eval_steps", "2", "--eval_episodes", "2", "--logger", "csv,tensorboard"]
    run_train(arguments + ["--generations", "2"], tmp_path)
    run_train(arguments + ["--generations", "4", "--resume"], tmp_path)  # the CSV and the curves go on
    name = "cartpole_swingup.cma.1.8"
    for csv_suffix, json_suffix in ((".hist.csv", ".hist.json"), (".log.csv", ".log.json")):
        columns, rows = read_csv(tmp_path / (name + csv_suffix))
        document = load(tmp_path, name, json_suffix)
        assert columns == document["columns"] and rows == document["rows"] and rows
    history = rows_by_name(load(tmp_path, name, ".hist.json"))
    scalars = tensorboard_scalars(tmp_path / "tensorboard" / name)
    assert [step for step, _ in scalars["train/fitness_mean"]] == [row["generation"] for row in history]
    assert [value for _, value in scalars["train/fitness_mean"]] == pytest.approx([row["fitness_mean"] for row in history])
    assert [step for step, _ in scalars["train/train_steps_total"]] == [0, 1, 2, 3]
    evaluations = rows_by_name(load(tmp_path, name, ".log.json"))
    assert [step for step, _ in scalars["eval/eval_score"]] == [row["generation"] for row in evaluations]
    assert [value for _, value in scalars["eval/eval_score"]] == pytest.approx([row["eval_score"] for row in evaluations])


@pytest.mark.slow
def test_seeds_share_a_log_dir_and_eval_steps_0_evaluates_only_at_the_stop(tmp_path):
    for seed in ("0", "1"):
        run_train(SWINGUP + ["--generations", "2", "--eval_steps", "0", "--eval_episodes", "2", "-s", seed], tmp_path)
    run_train(SWINGUP + ["--generations", "2", "--eval_steps", "0", "--eval_episodes", "2", "-s", "1",
                         "--run_name", "study-b.1"], tmp_path)
    names = ["cartpole_swingup.cma.1.8", "cartpole_swingup.cma.1.8.seed1", "study-b.1"]
    for name in names:
        assert [row["at_stop"] for row in rows_by_name(load(tmp_path, name, ".log.json"))] == [True]
        assert all(row["eval_score"] is None for row in rows_by_name(load(tmp_path, name, ".hist.json")))
        assert all(row["steps"] == row["train_steps"] for row in rows_by_name(load(tmp_path, name, ".hist.json")))
    # The same seed under another name is the same run.
    assert comparable(load(tmp_path, names[1], ".hist.json")) == comparable(load(tmp_path, names[2], ".hist.json"))
    assert load(tmp_path, names[0], ".json")["params"] != load(tmp_path, names[1], ".json")["params"]
