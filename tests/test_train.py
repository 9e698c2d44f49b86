"""train.py end to end: real mpiexec ranks, real environments, small sizes."""

import os
import signal
import subprocess
import sys
import time

import pytest

import broken_env

from conftest import (MPIRUN, MPIRUN_ONE_RANK, ROOT, comparable, descendants, load, rank_says, run_train,
                      start_train, train_command)
import mpi.protocol
import mpi.rank
import training.dispatcher
import training.evolution
import training.record
import training.settings

GAME = "cartpole_swingup"
QUICK = ["-e", "1", "--eval_steps", "2", "--eval_episodes", "2", "--sigma_init", "0.5"]


@pytest.mark.slow
def test_short_run_writes_all_four_files(tmp_path):
    completed = run_train([GAME, "-o", "cma", "-n", "2", "-t", "4", "--generations", "4"] + QUICK, tmp_path)
    name = "%s.cma.1.8" % GAME
    current = load(tmp_path, name, ".json")
    best = load(tmp_path, name, ".best.json")
    history = load(tmp_path, name, ".hist.json")
    evaluations = load(tmp_path, name, ".log.json")
    assert len(current["params"]) == 71 == current["meta"]["param_count"]
    assert len(best["params"]) == 71 and isinstance(best["score"], float)
    assert [row[0] for row in history["rows"]] == [0, 1, 2, 3]
    assert "fitness_mean" in history["columns"] and "sigma" in history["columns"]
    assert [row[0] for row in evaluations["rows"]] == [1, 3]
    assert best["score"] == max(row[evaluations["columns"].index("eval_score")] for row in evaluations["rows"])
    # One line per generation on the master only, and no pybullet/worker noise in it.
    generation_lines = [line for line in completed.stdout.splitlines() if line.startswith("gen ")]
    assert len(generation_lines) == 4
    assert "argv[0]" not in completed.stdout
    assert not [name for name in os.listdir(tmp_path) if name.startswith(".tmp-")]


def test_history_does_not_depend_on_the_layout(tmp_path):
    histories = []
    layouts = [(["-n", "1", "-t", "8"], ()), (["-n", "2", "-t", "4"], ()),
               (["-n", "4", "-t", "2"], MPIRUN + ("-n", "3")),  # 2 workers given, 4 asked for
               (["-n", "2", "-t", "4"], MPIRUN_ONE_RANK)]  # `mpirun python train.py`: one rank, which launches

    for index, (layout, launcher) in enumerate(layouts):
        log_dir = tmp_path / str(index)
        run_train([GAME, "-o", "openes", "--generations", "3", "-s", "7"] + layout + QUICK, log_dir, launcher)
        histories.append(comparable(load(log_dir, "%s.openes.1.8.seed7" % GAME, ".hist.json")))
    assert histories[0] == histories[1] == histories[2] == histories[3]
    assert len(histories[0]) == 3


@pytest.mark.parametrize("arguments, name", [
    (["CartPole-v1", "-o", "pepg", "-n", "2", "-t", "8", "--generations", "4", "--obs_norm", "-e", "2", "--eval_steps",
      "2", "--eval_episodes", "5"], "CartPole-v1.pepg.2.16"),
    # The hopper's recipe: a batch changes which episode a worker's env played before a candidate's, which
    # changed pybullet episodes until model.make_env settled the physics' contacts on every reset.
    (["bullet_hopper", "-n", "2", "-t", "4", "--generations", "4", "-s", "2", "--eval_steps", "2", "--eval_episodes",
      "2"], "bullet_hopper-h0.pepg.1.8.seed2")])
@pytest.mark.slow
def test_candidates_batched_in_messages_give_the_history_of_one_a_message(tmp_path, monkeypatch, arguments, name):
    # Untrained episodes of these games last a few milliseconds, so 2 workers get several candidates a message;
    # observation statistics travel per candidate inside the batch and are summed in candidate order.
    run_train(arguments, tmp_path / "batched")
    monkeypatch.setenv("TRAIN_TEST_BATCH_LIMIT", "1")
    run_train(arguments, tmp_path / "single")
    for suffix in (".hist.json", ".log.json"):
        assert comparable(load(tmp_path / "batched", name, suffix)) == comparable(load(tmp_path / "single", name, suffix))
    batched, single = load(tmp_path / "batched", name, ".json"), load(tmp_path / "single", name, ".json")
    assert batched["params"] == single["params"]
    assert batched["observation_normalization"] == single["observation_normalization"] is not None


def test_a_message_carries_several_candidates_only_when_episodes_are_short():
    settings = training.settings.parse_settings([GAME, "-n", "64", "-t", "4"])

    def first_batches(workers, candidate_s):
        dispatcher = training.dispatcher.JobDispatcher(None, range(1, workers + 1), settings, None)
        dispatcher.candidate_s[False] = candidate_s
        dispatcher.ungiven = settings.popsize
        dispatcher.first_round_share = -(-settings.popsize // workers)
        job = mpi.protocol.Job(0, 0, settings.popsize, 1, False, -1, "digest")
        return dispatcher.batch_size(job)

    assert first_batches(64, 0.04) == 4  # 64 workers, 40 ms episodes: an even share of the generation at once
    assert first_batches(64, 0.17) == 4  # 40 ms episodes slowed by 64 ranks on 2 cores (bench/master.py): the same
    assert first_batches(64, 1.0) == 1  # long episodes: one candidate a message, the load is balanced by demand
    assert first_batches(2, 0.03) == 1  # 2 workers: rank 0 is idle anyway
    assert first_batches(2, 1e-5) == 128  # trivial episodes: the whole share in one message
    dispatcher = training.dispatcher.JobDispatcher(None, range(1, 65), settings, None)
    assert dispatcher.batch_size(mpi.protocol.Job(0, 0, 256, 1, False, -1, "digest")) == 1  # nothing measured yet


def test_a_split_job_keeps_every_field_but_where_it_starts_and_how_many():
    import dataclasses
    # Every field set to a value of its own, so one that Job.split forgets would come out as its default
    values = {field.name: "value of %s" % field.name for field in dataclasses.fields(mpi.protocol.Job)}
    job = mpi.protocol.Job(**dict(values, index=10, count=7))
    first, rest = job.split(3)
    assert dataclasses.asdict(first) == dict(values, index=10, count=3)
    assert dataclasses.asdict(rest) == dict(values, index=13, count=4)
    assert job.split(7) == (job, None)


def test_once_every_job_is_given_the_master_waits_at_a_share_of_the_generation():
    pace = mpi.protocol.PollPace()
    assert pace.ceiling_s() == mpi.protocol.POLL_SLEEP_MAX_S
    pace.sleep_s = 0.002
    pace.found()
    assert pace.sleep_s == 0.001  # a message may hold a worker up: look again sooner
    started = time.monotonic()
    pace.unhurried(started - 0.002, training.dispatcher.GATHER_LATENCY_SHARE, training.dispatcher.GATHER_SLEEP_MAX_S)
    assert pace.ceiling_s() == mpi.protocol.POLL_SLEEP_MIN_S  # trivial generations: no sleep may hold them up
    pace.unhurried(started - 0.002, training.dispatcher.GATHER_LATENCY_SHARE, training.dispatcher.GATHER_SLEEP_MAX_S, expected_s=0.4)
    assert 0.008 <= pace.ceiling_s() <= 0.0081  # the last generation took 0.4 s: 2% of that
    pace.unhurried(started - 10.0, training.dispatcher.GATHER_LATENCY_SHARE, training.dispatcher.GATHER_SLEEP_MAX_S)
    assert pace.ceiling_s() == training.dispatcher.GATHER_SLEEP_MAX_S  # 2% of 10 s is more than the most it may sleep
    pace.unhurried(started - 0.6, training.dispatcher.GATHER_LATENCY_SHARE, training.dispatcher.GATHER_SLEEP_MAX_S)
    assert 0.012 <= pace.ceiling_s() <= 0.013  # 2% of the 0.6 s the generation has run
    pace.sleep_s = 0.011
    pace.sleep()
    assert pace.sleep_s == pytest.approx(pace.ceiling_s(), abs=1e-3) and pace.sleep_s > mpi.protocol.POLL_SLEEP_MAX_S
    pace.unhurried(time.monotonic(), training.dispatcher.GATHER_LATENCY_SHARE, training.dispatcher.GATHER_SLEEP_MAX_S)
    began = time.monotonic()
    pace.sleep()
    assert time.monotonic() - began < 0.005  # a sleep never outlasts the ceiling of the moment
    pace.sleep_s = sleep_before_found = 0.012
    pace.found()
    assert pace.sleep_s == sleep_before_found  # only the last result ends the generation: a result changes no pace
    pace.hurried()
    assert pace.sleep_s == mpi.protocol.POLL_SLEEP_MAX_S and pace.ceiling_s() == mpi.protocol.POLL_SLEEP_MAX_S
    pace.found()
    assert pace.sleep_s == mpi.protocol.POLL_SLEEP_MAX_S / 2


def test_a_long_gather_sleeps_through_its_quiet_stretch_in_halves(monkeypatch):
    pace = mpi.protocol.PollPace()
    clock = [100.0]
    monkeypatch.setattr(mpi.protocol.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(mpi.protocol.time, "sleep", lambda seconds: clock.__setitem__(0, clock[0] + seconds))
    pace.unhurried(100.0, training.dispatcher.GATHER_LATENCY_SHARE, training.dispatcher.GATHER_SLEEP_MAX_S, 0.8, quiet_s=0.8,
                   quiet_max_s=training.dispatcher.GATHER_QUIET_SLEEP_MAX_S)
    wakes = []
    while clock[0] < 100.8:
        pace.sleep()
        wakes.append(round(clock[0] - 100.0, 4))
    # Half the time left to 0.8 s each (0.4 capped at 0.25), until that is no more than the usual 2% of 0.8 s.
    assert wakes[:5] == [0.25, 0.5, 0.65, 0.725, 0.7625] and len(wakes) < 20, wakes
    assert max(later - earlier for earlier, later in zip(wakes, wakes[1:])) <= training.dispatcher.GATHER_QUIET_SLEEP_MAX_S
    # Without the quiet stretch the same wait wakes once every 2% of 0.8 s
    pace.unhurried(100.8, training.dispatcher.GATHER_LATENCY_SHARE, training.dispatcher.GATHER_SLEEP_MAX_S, 0.8)
    pace.sleep_s = 0.016
    steady = 0
    while clock[0] < 101.6:
        pace.sleep()
        steady += 1
    assert steady >= 49
    pace.hurried()
    assert pace.quiet_sleep_s() == 0.0


def test_after_a_message_a_wait_looks_again_before_it_sleeps(monkeypatch):
    pace, slept = mpi.protocol.PollPace(), []
    monkeypatch.setattr(pace, "sleep", lambda: slept.append(pace.sleep_s))
    looks = iter([None, "first"] + [None] * mpi.protocol.LOOKS_AFTER_FOUND + ["second"]
                 + [None] * (mpi.protocol.LOOKS_AFTER_FOUND + 1) + ["third"])
    assert mpi.protocol.wait_for(lambda: next(looks), pace=pace) == "first" and len(slept) == 1
    # MPICH shows about one arrived message a look: the next ones come into view within a few looks
    assert mpi.protocol.wait_for(lambda: next(looks), pace=pace) == "second" and len(slept) == 1
    assert mpi.protocol.wait_for(lambda: next(looks), pace=pace) == "third" and len(slept) == 2


GENERATIONS_FAULTS = """
import resource, sys
import numpy as np
import es, mpi.rank
if sys.argv[1] == "keep" and not mpi.rank.keep_freed_memory():
    sys.exit("no mallopt")
optimizer = es.PEPG(641, popsize=256, seed=3)
def generation():
    optimizer.ask()
    optimizer.tell(np.arange(256.0))
for _ in range(3):
    generation()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    generation()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def test_a_rank_keeps_the_memory_a_generation_frees_for_the_next():
    # Page faults of 20 generations of the replica's ask and tell at population 256, 641 parameters
    faults = {}
    for how in ("keep", "default"):
        counted = subprocess.run([sys.executable, "-c", GENERATIONS_FAULTS, how], cwd=ROOT, capture_output=True,
                                 text=True)
        if "no mallopt" in counted.stderr:
            pytest.skip("this C library has no mallopt: the allocator is left as it is")
        assert counted.returncode == 0, counted.stderr
        faults[how] = int(counted.stdout)
    assert faults["keep"] * 4 < faults["default"], faults


def test_the_tables_are_rewritten_at_most_once_a_second_during_a_run_and_whole_at_its_stop(tmp_path, monkeypatch):
    import json

    settings = training.settings.parse_settings([GAME, "--log_dir", str(tmp_path)])
    game = training.settings.game_of(settings)
    record, evolution = training.record.RunRecord(settings, game), training.evolution.new_evolution(settings, game)
    clock = [1000.0]
    monkeypatch.setattr(training.record.time, "monotonic", lambda: clock[0])

    def rows_on_disk():
        with open(record.paths["history"]) as stream:
            return [row[0] for row in json.load(stream)["rows"]]

    on_disk = []
    for generation, at_s in enumerate((0.0, 0.4, 0.9, 1.0, 1.5, 1.99, 2.0, 2.3)):
        clock[0] = 1000.0 + at_s
        record.history_rows.append(dict.fromkeys(record.HISTORY_COLUMNS, 0.5) | {"generation": generation})
        record.write_tables(evolution, everything=False)
        on_disk.append(rows_on_disk())
    # The first row makes the file; then a rewrite each time a second has passed since the last.
    assert on_disk == [[0], [0], [0], [0, 1, 2, 3], [0, 1, 2, 3], [0, 1, 2, 3], list(range(7)), list(range(7))]
    record.write_tables(evolution)  # a stop's
    assert rows_on_disk() == list(range(8))


def test_the_generation_digest_sees_one_changed_bit_anywhere():
    import numpy as np
    candidates = np.random.default_rng(0).standard_normal((256, 641))
    mean = candidates.mean(axis=0)
    digest = training.evolution.arrays_digest(candidates, mean)
    assert training.evolution.arrays_digest(np.asfortranarray(candidates), mean.copy()) == digest  # the values, not the layout
    assert training.evolution.arrays_digest(mean, candidates) != digest
    for row, column in ((0, 0), (17, 300), (255, 640)):
        drifted = candidates.copy()
        drifted[row, column] = np.nextafter(drifted[row, column], np.inf)  # one ulp: a BLAS build's difference
        assert training.evolution.arrays_digest(drifted, mean) != digest
    drifted_mean = mean.copy()
    drifted_mean[5] = np.nextafter(drifted_mean[5], -np.inf)
    assert training.evolution.arrays_digest(candidates, drifted_mean) != digest


# 1.6: the master's heartbeat comes before the Resync; pepg: its digest reads the noise, not the population
@pytest.mark.slow
@pytest.mark.parametrize("optimizer,delay_s", [("cma", "0"), ("cma", "1.6"), ("pepg", "0")])
def test_a_drifting_replica_is_resynchronised_and_changes_nothing(tmp_path, monkeypatch, optimizer, delay_s):
    arguments = [GAME, "-o", optimizer, "-n", "2", "-t", "4", "--generations", "3", "-s", "5"] + QUICK
    run_train(arguments, tmp_path / "plain")
    monkeypatch.setenv("TRAIN_TEST_PERTURB_REPLICA_OF_RANK", "2")
    monkeypatch.setenv("TRAIN_TEST_RESYNC_DELAY_S", delay_s)
    drifted = run_train(arguments, tmp_path / "drifted")
    assert "resynchronised a worker's optimizer replica 1 time(s)" in drifted.stdout
    name = "%s.%s.1.8.seed5" % (GAME, optimizer)
    assert comparable(load(tmp_path / "plain", name, ".hist.json")) == comparable(load(tmp_path / "drifted", name, ".hist.json"))


@pytest.mark.slow
def test_resumed_history_equals_the_uninterrupted_one(tmp_path):
    common = [GAME, "-o", "cma", "-n", "2", "-t", "4", "-s", "3"] + QUICK
    run_train(common + ["--generations", "5"], tmp_path / "straight")
    run_train(common + ["--generations", "2"], tmp_path / "resumed")
    refused = run_train(common + ["--generations", "5"], tmp_path / "resumed", expect_status=2)
    assert "--resume" in refused.stderr and "Traceback" not in refused.stderr
    # Resumed with another layout of the same population, which changes nothing but the ranks.
    relaid = [argument if argument not in ("2", "4") else {"2": "4", "4": "2"}[argument] for argument in common]
    assert relaid[relaid.index("-n") + 1] == "4" and relaid[relaid.index("-t") + 1] == "2"
    resumed_run = run_train(relaid + ["--generations", "5", "--resume", "--sigma_init", "0.9", "-o", "cma",
                                      "--weight_decay", "0.01"], tmp_path / "resumed")
    assert "note: --sigma_init 0.9 is ignored: a resumed run keeps its checkpoint's 0.5" in resumed_run.stdout
    assert "--optimizer" not in resumed_run.stdout  # given, but as the checkpoint has it
    assert "note: --weight_decay 0.01 is ignored: a resumed run keeps its checkpoint's None" in resumed_run.stdout
    assert "--num_worker" not in resumed_run.stdout and "4 workers" in resumed_run.stdout
    name = "%s.cma.1.8.seed3" % GAME
    straight = load(tmp_path / "straight", name, ".hist.json")
    resumed = load(tmp_path / "resumed", name, ".hist.json")
    assert comparable(straight) == comparable(resumed)
    assert load(tmp_path / "straight", name, ".json")["params"] == load(tmp_path / "resumed", name, ".json")["params"]


@pytest.mark.slow
def test_fresh_leaves_no_file_of_the_old_run(tmp_path):
    common = [GAME, "-n", "2", "-t", "4"] + QUICK
    run_train(common + ["--generations", "4"], tmp_path)  # evaluations at generations 1 and 3
    name = "%s.cma.1.8" % GAME
    assert os.path.exists(os.path.join(tmp_path, name + ".best.json"))
    old_best = load(tmp_path, name, ".best.json")
    run_train(common + ["--generations", "1", "--fresh"], tmp_path)  # its one evaluation is the one at the stop
    assert len(load(tmp_path, name, ".hist.json")["rows"]) == 1
    evaluations = load(tmp_path, name, ".log.json")
    assert [dict(zip(evaluations["columns"], row))["at_stop"] for row in evaluations["rows"]] == [True]
    best = load(tmp_path, name, ".best.json")
    assert best["generation"] == 1 and best["params"] != old_best["params"]


def test_evaluations_ignore_arrival_order_and_a_nan_one_is_never_the_best():
    import numpy as np

    import es
    settings = training.settings.parse_settings([GAME, "-n", "1", "-t", "2"])
    rewards = np.random.default_rng(0).normal(100.0, 30.0, 32)
    results = [mpi.protocol.Result(0, index, False, ((1.0,),), (10,), 0.0, 0.0) for index in range(2)]
    # Evaluation episodes singly and in batches, as the dispatcher may send them.
    results += [mpi.protocol.Result(0, index, True, ((rewards[index],),), (10,), 0.0, 0.0) for index in range(16)]
    results += [mpi.protocol.Result(0, first, True, tuple((rewards[index],) for index in range(first, first + 4)),
                                    (10,) * 4, 0.0, 0.0) for first in range(16, 32, 4)]
    scores = set()
    for seed in range(50):
        order = np.random.default_rng(seed).permutation(len(results))
        scores.add(float(np.mean(training.dispatcher.summarise(settings, [results[i] for i in order]).eval_rewards)))
    assert len(scores) == 1

    evolution = training.evolution.Evolution(es.make_optimizer("cma", 6, 8, seed=1))
    evolution.conclude(np.arange(8.0), float("nan"), -1, retrain=True)
    assert evolution.best_eval_score is None
    evolution.conclude(np.arange(8.0), 5.0, -1, retrain=True)
    assert evolution.best_eval_score == 5.0 and evolution.best_eval_generation == 1


def test_a_checkpoint_from_before_a_setting_existed_resumes_with_its_default():
    saved = dict(vars(training.settings.parse_settings([GAME, "-n", "3", "--retrain"])))
    del saved["job_timeout"]  # as written by a version without the flag
    saved["setting_since_removed"] = 1
    settings = training.settings.settings_from_checkpoint(saved, generations=9)
    assert (settings.num_worker, settings.retrain, settings.generations) == (3, True, 9)
    assert settings.job_timeout == training.settings.Settings(GAME).job_timeout


@pytest.mark.parametrize("optimizer", ["cma", "pepg", "ses", "openes", "ga"])
def test_retrain_returns_to_the_best_evaluated_mean(optimizer):
    import numpy as np

    import es
    evolution = training.evolution.Evolution(es.make_optimizer(optimizer, 6, 16, seed=2))
    fitness = np.arange(16, dtype=float)
    evolution.conclude(fitness, 10.0, -1, retrain=True)  # the first evaluation is the best so far
    best = evolution.best_eval_params.copy()
    evolution.conclude(fitness, 5.0, -1, retrain=True)   # a worse one: back to the best mean
    assert np.array_equal(evolution.optimizer.current_param(), best)
    evolution.conclude(fitness, 4.0, -1, retrain=False)  # without --retrain the update stands
    assert not np.array_equal(evolution.optimizer.current_param(), best)
    assert evolution.best_eval_score == 10.0 and evolution.best_eval_generation == 0


@pytest.mark.parametrize("args, message", [
    (["no_such_game"], "unknown game"),
    ([GAME, "-n", "0"], "--num_worker"),
    ([GAME, "--sigma_init", "-1"], "--sigma_init"),
    ([GAME, "--resume"], "no checkpoint"),
    ([GAME, "--sigma_decay", "0.99"], "does not apply to -o cma"),
    ([GAME, "-o", "cma", "--antithetic"], "--antithetic"),
    ([GAME, "-s", "-4"], "--seed_start"),
    ([GAME, "--generations", "0"], "--generations"),
    ([GAME, "--job_timeout", "-1"], "--job_timeout"),
    ([GAME, "--time_limit", "inf"], "--time_limit"),
    ([":NoModule-v0"], "cannot import"),
    ([GAME, "-n", "lots"], "invalid int value"),
    ([GAME, "-o", "ga", "-n", "2", "-t", "4"], "keeps no member"),
])
def test_usage_errors_are_one_line_with_status_2(tmp_path, args, message):
    completed = run_train(args, tmp_path, expect_status=2, timeout=60)
    assert message in completed.stderr
    assert "Traceback" not in completed.stderr
    assert len(completed.stderr.strip().splitlines()) == 1


def test_a_corrupt_checkpoint_is_refused_in_one_line(tmp_path):
    with open(os.path.join(tmp_path, "%s.cma.1.32.ckpt" % GAME), "wb") as stream:
        stream.write(b"not a checkpoint at all")
    completed = run_train([GAME, "-n", "2", "-t", "16", "--resume"], tmp_path, expect_status=2, timeout=60)
    assert "is not a checkpoint of train.py" in completed.stderr and "--fresh" in completed.stderr
    assert "Traceback" not in completed.stderr and len(completed.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_a_failing_environment_ends_the_job_quickly_with_its_seed(tmp_path):
    started = time.monotonic()
    completed = run_train(["tests.broken_env:BrokenAfterSteps-v0", "-n", "2", "-t", "2", "--generations", "50"],
                          tmp_path, expect_status=None, timeout=60)
    assert time.monotonic() - started < 30
    assert completed.returncode != 0
    assert "episode seed" in completed.stderr and "rank" in completed.stderr
    assert "BrokenAfterSteps" in completed.stderr


@pytest.mark.slow
def test_a_hung_environment_ends_the_job_after_the_job_timeout(tmp_path):
    started = time.monotonic()
    completed = run_train(["tests.broken_env:HangsInStep-v0", "-n", "2", "-t", "2", "--generations", "50",
                           "--job_timeout", "3"], tmp_path, expect_status=None, timeout=60)
    assert time.monotonic() - started < 30
    assert completed.returncode != 0
    assert "has returned nothing for 3 s" in completed.stderr and "--job_timeout" in completed.stderr
    assert "HangsInStep" in completed.stderr and "episode seed" in completed.stderr
    assert "Traceback" not in completed.stderr


@pytest.mark.slow
def test_a_worker_failing_early_in_a_generation_keeps_the_one_before(tmp_path):
    game = "tests.broken_env:FailsInTheSecondGeneration-v0"
    completed = run_train([game, "-n", "1", "-t", "4", "--generations", "5"] + QUICK, tmp_path,
                          expect_status=None, timeout=60)
    assert completed.returncode != 0
    assert "generation 1, candidate 0" in completed.stderr and "second generation" in completed.stderr
    name = "tests.broken_env_FailsInTheSecondGeneration-v0.cma.1.4"  # the ':' is no part of a file name
    assert "`--resume --generations 2` continues the run and evaluates the mean" in completed.stdout
    assert [row[0] for row in load(tmp_path, name, ".hist.json")["rows"]] == [0]  # generation 0 is on disk
    assert load(tmp_path, name, ".json")["generation"] == 1
    assert not [entry for entry in os.listdir(tmp_path) if entry.startswith(".tmp-")]


@pytest.mark.slow
def test_a_stop_signal_ends_a_run_whose_worker_hangs(tmp_path):
    stuck = tmp_path / "stuck"
    stuck.mkdir()
    process = start_train(["tests.broken_env:HangsInStep-v0", "-n", "2", "-t", "2"], tmp_path / "log",
                          env=dict(os.environ, **{broken_env.HANG_DIR_VARIABLE: str(stuck)}))
    deadline = time.monotonic() + 60  # a loaded machine takes a while to start the ranks
    while len(os.listdir(stuck)) < 2 and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.2)
    assert len(os.listdir(stuck)) == 2, "the two workers did not get stuck in their first episode"
    process.send_signal(signal.SIGTERM)
    started = time.monotonic()
    _, stderr = process.communicate(timeout=60)
    assert time.monotonic() - started < 25
    assert process.returncode != 0
    assert "still in an episode" in stderr and "Traceback" not in stderr


@pytest.mark.slow
def test_the_launcher_leaves_stdin_to_the_caller(tmp_path):
    lines = tmp_path / "lines.txt"
    lines.write_text("a\nb\nc\n")
    with open(lines) as stdin:
        command = train_command([GAME, "-n", "1", "-t", "2", "--generations", "1"], tmp_path / "log")
        subprocess.run(command, cwd=ROOT, stdin=stdin, capture_output=True, timeout=60, check=True)
        assert os.lseek(stdin.fileno(), 0, os.SEEK_CUR) == 0  # a shell loop reading it gets every line


def processes_mentioning(text):
    """Pids of running processes whose command line contains `text`."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open("/proc/%s/cmdline" % entry, "rb") as stream:
                    if text.encode() in stream.read():
                        found.append(int(entry))
            except OSError:
                continue
    return still_running(found)


# Not sooner than 0.3 s: in the first 30-80 ms (measured here) Python itself starts, before train.py's first line,
# and a Ctrl-C there ends it with Python's own traceback.
@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [0.3, 0.7, 1.1])
def test_ctrl_c_while_starting_ends_every_rank(tmp_path, delay_s):
    # Wherever start-up the signal lands (the launcher's imports and checks, mpiexec starting the ranks, their
    # imports, MPI's start), the whole job ends at once with one `stopped:` line: no rank is left waiting for
    # one that is gone, no traceback, and no rank is said to have died. (In CI a signal that reached mpiexec
    # before it had started the ranks was lost, and the run trained on.)
    process = start_train([GAME, "-n", "2", "-t", "4"], tmp_path)
    time.sleep(delay_s)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=30)
    # The launcher says it on stderr; the master, if its loop had begun, on stdout with what it saved.
    said = [line for line in (stdout + stderr).splitlines() if line.startswith(("stopped:", "error:", "Traceback"))]
    assert len(said) == 1 and said[0].startswith("stopped: interrupted"), stdout + stderr
    assert process.returncode in (0, 130), stderr  # 0: the master's loop had begun, and it saved and stopped
    deadline = time.monotonic() + 10
    while processes_mentioning(str(tmp_path)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not processes_mentioning(str(tmp_path))


LONG_RUN = 60  # generations: many more than pass before a background run is interrupted (about 10)


@pytest.fixture(scope="module")
def uninterrupted_history(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("uninterrupted")
    run_train([GAME, "-n", "2", "-t", "4", "--generations", str(LONG_RUN)] + QUICK, log_dir)
    return comparable(load(log_dir, "%s.cma.1.8" % GAME, ".hist.json"))


def start_training_and_wait_for_a_generation(log_dir):
    """A long cartpole run in the background, returned once its first generation is on disk."""
    process = start_train([GAME, "-n", "2", "-t", "4"] + QUICK, log_dir)
    deadline = time.monotonic() + 60
    while not os.path.exists(os.path.join(log_dir, "%s.cma.1.8.hist.json" % GAME)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return process


def rank_process(launcher_pid, rank):
    """The pid of MPI rank `rank` among the descendants of `launcher_pid` (read from /proc)."""
    for pid in descendants(launcher_pid)[1:]:
        try:
            with open("/proc/%d/environ" % pid, "rb") as stream:
                environment = stream.read().split(b"\0")
        except OSError:
            continue
        if rank_says(environment, rank):
            return pid
    raise AssertionError("rank %d not found below pid %d" % (rank, launcher_pid))


@pytest.mark.slow
@pytest.mark.parametrize("normalising", [[], ["--obs_norm"]], ids=["raw", "obs_norm"])
def test_candidates_with_non_finite_rewards_rank_last_and_the_run_goes_on(tmp_path, normalising):
    # With --obs_norm, a NaN candidate's observations are left out of the statistics its batch carries.
    completed = run_train(["tests.broken_env:NaNRewardSometimes-v0", "-n", "2", "-t", "4", "--generations", "3"]
                          + QUICK + normalising, tmp_path)
    assert "non-finite rewards; they rank last" in completed.stderr
    assert "RuntimeWarning" not in completed.stderr  # said once by the master, not by every rank's optimizer
    history = load(tmp_path, "tests.broken_env_NaNRewardSometimes-v0.cma.1.8", ".hist.json")
    assert len(history["rows"]) == 3
    assert all(isinstance(row[history["columns"].index("fitness_mean")], float) for row in history["rows"])


@pytest.mark.slow
def test_a_killed_worker_ends_the_job_and_leaves_valid_files(tmp_path, uninterrupted_history):
    process = start_training_and_wait_for_a_generation(tmp_path)
    name = "%s.cma.1.8" % GAME
    time.sleep(0.3)  # into the run, well short of LONG_RUN generations
    worker = rank_process(process.pid, rank=1)
    os.kill(worker, signal.SIGKILL)
    started = time.monotonic()
    process.wait(timeout=30)
    assert time.monotonic() - started < 30
    assert process.returncode != 0
    for suffix in (".json", ".hist.json", ".log.json"):
        load(tmp_path, name, suffix)  # parses: nothing torn
    if os.path.exists(os.path.join(tmp_path, name + ".best.json")):
        load(tmp_path, name, ".best.json")
    assert len(load(tmp_path, name, ".hist.json")["rows"]) < LONG_RUN
    # The checkpoint is whole too: the run continues from the last completed generation as if never stopped.
    resumed = run_train([GAME, "-n", "2", "-t", "4", "--resume", "--generations", str(LONG_RUN)] + QUICK, tmp_path)
    assert "resuming" in resumed.stdout
    assert comparable(load(tmp_path, name, ".hist.json")) == uninterrupted_history


def still_running(pids):
    """Those of `pids` that exist and are not zombies."""
    running = []
    for pid in pids:
        try:
            with open("/proc/%d/stat" % pid) as stream:
                state = stream.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            running.append(pid)
    return running


@pytest.mark.slow
def test_a_killed_launcher_takes_every_rank_with_it_and_saves(tmp_path, uninterrupted_history):
    process = start_training_and_wait_for_a_generation(tmp_path)
    ranks = [rank_process(process.pid, rank) for rank in (0, 1, 2)]
    process.kill()  # SIGKILL: the launcher gets no chance to clean up; mpiexec and the ranks must not outlive it
    process.wait(timeout=30)
    deadline = time.monotonic() + 30
    while still_running(ranks) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not still_running(ranks)
    name = "%s.cma.1.8" % GAME
    assert 1 <= len(load(tmp_path, name, ".hist.json")["rows"]) < LONG_RUN
    resumed = run_train([GAME, "-n", "2", "-t", "4", "--resume", "--generations", str(LONG_RUN)] + QUICK, tmp_path)
    assert "resuming" in resumed.stdout
    assert comparable(load(tmp_path, name, ".hist.json")) == uninterrupted_history


@pytest.mark.slow
def test_sigint_saves_and_stops_cleanly(tmp_path, uninterrupted_history):
    process = start_training_and_wait_for_a_generation(tmp_path)
    name = "%s.cma.1.8" % GAME
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=30)
    assert process.returncode == 0, stdout + stderr
    assert "interrupted" in stdout and "--resume" in stdout
    completed_generations = len(load(tmp_path, name, ".hist.json")["rows"])
    assert 1 <= completed_generations < LONG_RUN
    resumed = run_train([GAME, "-n", "2", "-t", "4", "--resume", "--generations", str(LONG_RUN)] + QUICK, tmp_path)
    assert "resuming" in resumed.stdout
    assert comparable(load(tmp_path, name, ".hist.json")) == uninterrupted_history
