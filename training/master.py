"""Rank 0: the generation loop (run_master, run_generations), what each generation records and saves, and the
evaluation of the mean when a run stops."""

import dataclasses
import os
import signal
import sys
import time
from typing import Optional

import numpy as np

import mpi.rank
import run_files
from mpi import protocol
from training.dispatcher import (JobDispatcher, RunEndingError, describe_ranks, evaluation_rewards, stop_workers,
                                 summarise)
from training.jobs import evaluation_job, plan_jobs
from training.record import LogWriteError, RunRecord, log_writes


@dataclasses.dataclass
class GenerationSummary:
    generation: int
    fitness: np.ndarray
    steps: int  # training and evaluation
    train_steps: int
    train_steps_total: int  # over the whole run, resumes included
    episode_cap: int
    eval_rewards: Optional[np.ndarray]
    eval_score: Optional[float]
    duration_s: float
    rollout_s: float
    optimizer_s: float
    sync_s: float
    num_workers: int


def stop_reason(settings, evolution, last_eval_score, invocation_elapsed_s, train_steps_total):
    if settings.target is not None and last_eval_score is not None and last_eval_score >= settings.target:
        return "evaluation %.2f reached the target %.2f" % (last_eval_score, settings.target)
    if settings.generations is not None and evolution.generation >= settings.generations:
        return "completed %d generations" % evolution.generation
    if settings.steps is not None and train_steps_total >= settings.steps:
        return "%d training steps taken (--steps %d)" % (train_steps_total, settings.steps)
    if settings.time_limit is not None and invocation_elapsed_s >= settings.time_limit:
        return "time limit of %ss reached" % settings.time_limit
    return None


def run_master(channel, start, hosts=None):
    """Rank 0: run the generation loop from `start` (checks.StartPoint) until a stop; `hosts`, the host of each rank.

    The messages, in order: Start to every worker; each generation, Jobs out and Results in (with Heartbeats
    from busy workers, a ResyncRequest answered by a Resync, a Failure that ends the run), then Conclude to
    every worker; at the end Stop, answered by each worker's Stop (stop_workers). A run-ending error leaves
    with its one line (RunEndingError); a rank that cannot be reached ends the job without the Stop.
    """
    interrupted = []
    for signum in mpi.rank.STOP_SIGNALS:
        signal.signal(signum, lambda number, _frame: interrupted.append(number))
    settings, game, evolution = start.settings, start.game, start.evolution
    record = open_record(start)
    worker_ranks = range(1, channel.size)
    channel.send_to_each(protocol.Start(settings, evolution.state()), worker_ranks)
    print("%s: %s, %d parameters, population %d, %d workers, %d episode(s) per fitness, logs in %s"
          % (settings.run_name, settings.optimizer, game.param_count, settings.popsize,
             len(worker_ranks), settings.num_episode, settings.log_dir), flush=True)
    record.open_sinks(settings.logger)
    try:
        dispatcher = JobDispatcher(channel, worker_ranks, settings, evolution.optimizer, settings.job_timeout or None,
                                   settings.silence_timeout or None, hosts)
        try:
            reason = run_generations(channel, settings, record, evolution, dispatcher, interrupted)
        except RunEndingError as error:
            raise_with_what_is_saved(error, record, evolution)
        unreachable = dispatcher.unreachable_ranks()
        close_run(settings, record, evolution, dispatcher, interrupted, reason, unreachable, hosts)
    finally:
        record.close_sinks()
        record.journal.close()
    if unreachable:
        # No handshake with a rank that cannot hear it (and a send to it may crash this process): the job ends here.
        print("error: %s silent for %.0f s or more, so the job is ended rather than stopped: everything is saved; "
              "continue with --resume once every host is back" % (
                  describe_ranks(unreachable, hosts), protocol.UNREACHABLE_S), file=sys.stderr, flush=True)
        channel.abort(1)
    stop_workers(channel, reason)
    return 0


def open_record(start):
    """The run's RunRecord, its files made ready: a resume's rows taken back, a --fresh start's old files set aside,
    what a killed save left removed, the journal made the rows the run has."""
    record = RunRecord(start.settings, start.game)
    if start.saved is not None:
        for note in start.notes:
            print(note, flush=True)
        record.restore(start.saved)
        print("resuming %s after generation %d" % (start.settings.run_name, start.evolution.generation - 1), flush=True)
    # --fresh: no file of the old run may pass for the new one's, and none is lost before the new run
    # has a generation on disk: they wait in NAME.replaced/ until then.
    elif run_files.set_aside(record.replaceable_places(), record.aside_directory):
        print("--fresh: the old run's files are in %s until this run saves its first generation"
              % record.aside_directory, flush=True)
    run_files.remove_unfinished_writes(record.paths.values())  # left by a run killed while saving
    with log_writes(record):
        record.rewrite_journal()  # the rows the run has, none past its checkpoint (none at all for a new run)
    return record


def raise_with_what_is_saved(error, record, evolution):
    """Re-raise a run-ending error with what is on disk and how to go on, the tables brought up to date first."""
    if evolution.generation > 0 and not os.path.exists(record.paths["best"]):
        print("note: no %s was written; `--resume --generations %d` continues the run and evaluates the "
              "mean when it stops" % (record.paths["best"], evolution.generation + 1), flush=True)
    if isinstance(error, LogWriteError):
        raise error
    try:
        record.write_tables(evolution)  # every row the journal has, for whoever looks next
    except OSError:
        pass
    saved = ("generation %d is saved in %s; continue with --resume" % (
        record.saved_generations - 1, record.paths["current"]) if record.saved_generations else
        "no generation was saved")
    raise type(error)("%s; %s" % (error, saved)) from None


def close_run(settings, record, evolution, dispatcher, interrupted, reason, unreachable, hosts):
    """After the last generation: the evaluation at the stop if due, everything synced, the `stopped:` line."""
    if dispatcher.resyncs:
        print("resynchronised a worker's optimizer replica %d time(s): its numpy/BLAS results differ from rank 0's"
              % dispatcher.resyncs, flush=True)
    if evolution.generation == 0:
        if not settings.resume and run_files.put_back(record.replaceable_places(), record.aside_directory):
            print("the old run's files are back in %s" % settings.log_dir, flush=True)
        print("stopped: %s before any generation completed" % reason, flush=True)
        return
    if unreachable:
        print("note: no evaluation at the stop: %s silent" % describe_ranks(unreachable, hosts), flush=True)
    elif needs_stop_evaluation(record, evolution):
        evaluate_at_stop(settings, record, evolution, dispatcher, interrupted)
    with log_writes(record):
        record.write_tables(evolution)
        record.journal.sync()  # a clean stop leaves everything on disk: the rows, then the checkpoint
        run_files.sync_file(record.paths["checkpoint"])
    print("stopped: %s; generation %d is saved in %s (continue with --resume)"
          % (reason, evolution.generation - 1, record.paths["current"]), flush=True)


def run_generations(channel, settings, record, evolution, dispatcher, interrupted):
    """Generations until a stop; every concluded generation is on disk when this returns. Returns why it stopped."""
    worker_ranks = dispatcher.worker_ranks
    started_at = time.monotonic()
    pending_summary = None
    previous_conclude_s = 0.0
    reason = stop_reason(settings, evolution, None, 0.0, record.train_steps_total)
    while reason is None:
        generation_started_at = time.monotonic()
        # The state between generations, before this generation's ask: the checkpoint of the
        # last generation and the answer to a worker whose replica disagrees.
        generation_state = evolution.state()
        ask_started_at = time.monotonic()
        evolution.candidates()
        ask_s = time.monotonic() - ask_started_at
        dispatcher.start(plan_jobs(settings, evolution), generation_state)
        if pending_summary is not None:  # recorded while the workers roll out
            finish_generation(record, evolution, generation_state, pending_summary, started_at)
            pending_summary = None
        results = dispatcher.finish(lambda: bool(interrupted))
        if results is None:
            reason = "interrupted by %s" % mpi.rank.stop_signal_text(interrupted[0])
            break
        results_done_at = time.monotonic()
        outcome = summarise(settings, results)
        fitness, episode_cap, eval_rewards = outcome.fitness, outcome.episode_cap, outcome.eval_rewards
        eval_score = float(np.mean(eval_rewards)) if eval_rewards is not None else None
        conclude = protocol.Conclude(evolution.generation, fitness, eval_score, episode_cap,
                                         outcome.observation_stats)
        channel.send_to_each(conclude, worker_ranks)
        # The generation's synchronisation: the master until the Conclude left, then each worker
        # until its next job started (its replica's update, the next jobs' arrival).
        sync_s = previous_conclude_s + sum(result.setup_s for result in results) / len(worker_ranks)
        previous_conclude_s = time.monotonic() - results_done_at
        generation = evolution.generation
        optimizer_started_at = time.monotonic()
        evolution.conclude(fitness, eval_score, episode_cap, settings.retrain, outcome.observation_stats)
        record.train_steps_total += outcome.train_steps
        finished_at = time.monotonic()
        duration_s = finished_at - generation_started_at
        pending_summary = GenerationSummary(
            generation, fitness, outcome.train_steps + outcome.eval_steps, outcome.train_steps,
            record.train_steps_total, episode_cap, eval_rewards, eval_score, duration_s,
            rollout_s=sum(result.rollout_s for result in results),
            optimizer_s=finished_at - optimizer_started_at + ask_s, sync_s=sync_s, num_workers=len(worker_ranks))
        reason = stop_reason(settings, evolution, eval_score, time.monotonic() - started_at, record.train_steps_total)
    if pending_summary is not None:
        finish_generation(record, evolution, evolution.state(),
                          pending_summary, started_at)
    return reason


def finish_generation(record, evolution, evolution_state, summary, started_at):
    """Record and checkpoint a concluded generation; `evolution_state` is its state before the next ask."""
    elapsed_s = record.elapsed_before_s + time.monotonic() - started_at
    with log_writes(record):
        record.add(summary, evolution, elapsed_s)
        record.save(evolution, evolution_state, elapsed_s)
    run_files.remove_aside(record.aside_directory)  # --fresh: the new run is on disk, the old one can go


def needs_stop_evaluation(record, evolution):
    """True unless the mean the run stops with has been evaluated: by the last generation, or by an earlier stop."""
    if record.history_rows and record.history_rows[-1]["eval_score"] is not None:
        return False
    last = record.evaluation_rows[-1] if record.evaluation_rows else None
    return not (last is not None and last["at_stop"] and last["generation"] == evolution.generation)


def evaluate_at_stop(settings, record, evolution, dispatcher, interrupted):
    """Evaluate the mean the run stops with (--eval_episodes fresh episodes), so every run that completed a
    generation leaves a best file; a further Ctrl-C (or SIGTERM) skips it."""
    signals_before = len(interrupted)
    # The state saved last: an interrupted generation has asked the optimizer since, which a checkpoint must not hold.
    state = record.saved_evolution
    print("evaluating the mean over %d fresh episodes before stopping (Ctrl-C again skips this)"
          % settings.eval_episodes, flush=True)
    started_at = time.monotonic()
    dispatcher.start([evaluation_job(settings, evolution.generation, evolution.state_digest())], state)
    results = dispatcher.finish(lambda: len(interrupted) > signals_before)
    if results is None:
        print("skipped the evaluation at the stop", flush=True)
        return
    elapsed_s = record.history_rows[-1]["elapsed_s"] + time.monotonic() - started_at
    with log_writes(record):
        record.add_stop_evaluation(evolution, evaluation_rewards(results), elapsed_s)
        record.save(evolution, state, record.history_rows[-1]["elapsed_s"])
