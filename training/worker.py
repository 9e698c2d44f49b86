"""Ranks 1..N: take jobs, roll out their candidates, send back fitness scalars (run_worker, run_job), and take
the master's state when a replica drifts (resynchronise)."""

import collections
import dataclasses
import math
import os
import platform
import sys
import time
import traceback

import mpi.rank
from mpi import protocol
from training.evolution import Evolution, model_module, training_max_steps, training_progress_weight
from training.jobs import candidate_seed, describe_job
from training.settings import game_of


# How often a worker in an episode looks for the master's Stop, between two env steps: a look is an MPI progress
# pass of some microseconds, which every step of a 1 ms env would feel; a stop waits for it at most this long.
STOP_LOOK_S = 0.1
FAILURE_GRACE_S = 10.0  # how long a failed worker waits for the master to end the job before it does
PERTURB_REPLICA_VARIABLE = "TRAIN_TEST_PERTURB_REPLICA_OF_RANK"  # tests: make one worker's replica drift
RESYNC_DELAY_VARIABLE = "TRAIN_TEST_RESYNC_DELAY_S"  # tests: how long that worker waits before it asks for a resync


def run_worker(channel):
    """Ranks 1..N: build the replica the master's Start holds, then take its messages until a Stop.

    The messages: Start (or an early Stop) first; then Jobs, each answered by one Result (a Heartbeat each
    HEARTBEAT_S while a job runs); a Job whose digest this replica does not share sends a ResyncRequest and takes
    the Resync's state; each Conclude advances the replica; a Stop, seen even between two env steps, is answered
    by a Stop. A failure is sent as a Failure (report_failure), for the master to end the job.
    """
    # pybullet prints from C to stdout when it connects; keep the master's log clean.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    mpi.rank.leave_stop_signals_to_the_master()

    _, start = channel.receive(protocol.MASTER_RANK)
    if isinstance(start, protocol.Stop):
        channel.send(protocol.Stop("stopped"), protocol.MASTER_RANK)
        channel.flush()
        return 0
    settings = start.settings
    model = model_module()
    game = game_of(settings)
    policy = model.make_model(game)
    env = model.make_env(game)
    evolution = Evolution.from_state(settings, game, start.evolution_state)
    if os.environ.get(PERTURB_REPLICA_VARIABLE) == str(channel.rank):  # fault injection for the tests
        evolution.optimizer.set_mu(evolution.optimizer.current_param() + 1e-9)
    channel.send(protocol.Ready(), protocol.MASTER_RANK)
    inbox = collections.deque()
    concluded_at = None  # when the last Conclude arrived, until the next job starts

    def check_master_heard():
        if settings.silence_timeout and time.monotonic() - channel.last_received_at > settings.silence_timeout:
            # The master (or the way to it) is gone: a rank cut off from it must not run on forever.
            os.write(2, ("error: rank %d on host %s has heard nothing from the master for %.0f s: it is unreachable "
                         "or gone; ending this rank\n" % (channel.rank, platform.node(), settings.silence_timeout)
                         ).encode())
            mpi.rank.ending_on_purpose()
            os._exit(1)

    looked_at = [time.monotonic()]  # when heartbeat last looked for a Stop

    def heartbeat():
        """After every env step: say this rank is alive, and give up the job once a Stop has come."""
        now = time.monotonic()
        if now - channel.last_sent_at > protocol.HEARTBEAT_S:
            channel.send(protocol.Heartbeat(), protocol.MASTER_RANK)
        if now - looked_at[0] > STOP_LOOK_S:  # a slow env's episode may last minutes: a stop must not wait for it
            looked_at[0] = now
            take_from_master(channel, inbox)
            if any(isinstance(message, protocol.Stop) for message in inbox):
                raise StopArrived()

    def next_message():
        # Everything that has arrived first, so a Stop behind queued jobs is seen before they run.
        take_from_master(channel, inbox)
        stops = [message for message in inbox if isinstance(message, protocol.Stop)]
        return stops[0] if stops else inbox.popleft() if inbox else None

    while True:
        message = protocol.wait_for(next_message, check_master_heard)
        if isinstance(message, protocol.Stop):
            break
        if isinstance(message, protocol.Conclude):
            concluded_at = time.perf_counter()
            evolution.conclude(message.fitness, message.eval_score, message.episode_cap, settings.retrain,
                               message.observation_stats)
            continue
        if evolution.state_digest() != message.state_digest:
            resynchronised = resynchronise(channel, settings, game, message, inbox, check_master_heard)
            if resynchronised is None:
                break  # the master stopped the run meanwhile
            evolution = resynchronised
        setup_s = 0.0 if concluded_at is None else time.perf_counter() - concluded_at
        concluded_at = None
        try:
            result = run_job(channel.rank, settings, game, evolution, policy, env, message, setup_s, heartbeat)
        except StopArrived:
            break  # the master drops results once it has said stop: the episode is left unfinished
        channel.send(result, protocol.MASTER_RANK)
    env.close()
    channel.send(protocol.Stop("stopped"), protocol.MASTER_RANK)
    channel.flush()
    return 0


def take_from_master(channel, inbox):
    """Append to `inbox`, in order, every message the master sent that has arrived. Its Heartbeats are not
    kept: that the master is there is all they say, and receiving one has already restarted the silence clock."""
    arrived = channel.poll(protocol.MASTER_RANK)
    while arrived is not None:
        if not isinstance(arrived[1], protocol.Heartbeat):
            inbox.append(arrived[1])
        arrived = channel.poll(protocol.MASTER_RANK)


def resynchronise(channel, settings, game, job, inbox, check_master_heard):
    """The master's replica for `job`'s generation, or None if the run stops first (the Stop stays in `inbox`
    for the worker's loop). Jobs that arrive meanwhile wait in `inbox` behind it."""
    time.sleep(float(os.environ.get(RESYNC_DELAY_VARIABLE) or 0))  # fault injection for the tests
    channel.send(protocol.ResyncRequest(job.generation), protocol.MASTER_RANK)

    def answer():
        take_from_master(channel, inbox)
        return next((message for message in inbox if isinstance(message, (protocol.Resync, protocol.Stop))),
                    None)

    message = protocol.wait_for(answer, check_master_heard)
    if isinstance(message, protocol.Stop):
        return None
    inbox.remove(message)
    evolution = Evolution.from_state(settings, game, message.evolution_state)
    if evolution.state_digest() != job.state_digest:
        raise RuntimeError("rank %d cannot reproduce the master's candidates of generation %d even from its state"
                           % (channel.rank, job.generation))
    return evolution


def run_job(rank, settings, game, evolution, policy, env, job, setup_s, heartbeat=None):
    """The episodes of a job's candidates, one after another. Training episodes gather observation
    statistics and score the shaped reward (--remove_alive_bonus, --fall_penalty, --progress_weight,
    capped at --train_max_steps); evaluations score the env's own reward over its whole episode.
    `heartbeat` is called after every step (it tells the master this rank is alive, and raises StopArrived once the
    master has said stop)."""
    model = model_module()
    started_at = time.perf_counter()
    training = not job.evaluation
    policy.set_observation_normalization(evolution.observation_normalization())
    max_len, shaping = job.max_len, {}
    if training:  # what is done to a reward before it becomes fitness: here, and in model.simulate
        shaping = {"reward_offset": game.alive_bonus * settings.remove_alive_bonus,
                   "fall_penalty": settings.fall_penalty,
                   "progress_weight": training_progress_weight(settings, job.generation)}
        cap = training_max_steps(settings, job.generation)
        if cap:
            max_len = cap if max_len <= 0 else min(max_len, cap)
    rewards, steps, stats = [], [], []
    for index in range(job.index, job.index + job.count):
        observation_stats = model.ObservationStats(game.input_size) if training and settings.obs_norm else None
        try:
            policy.set_model_params(evolution.params_for(job, index))
            episode_rewards, episode_steps = model.simulate(
                policy, env, num_episode=job.num_episode,
                seed=candidate_seed(settings, evolution.optimizer, job, index),
                train_mode=training, max_len=max_len, observation_stats=observation_stats, step_callback=heartbeat,
                **shaping)
        except StopArrived:
            raise  # no failure of the candidate: the worker's heartbeat saw the master's Stop
        except model.NonFiniteError:
            # A candidate that drives the physics to NaN is a bad candidate, not a broken run: it ranks last.
            episode_rewards, episode_steps, observation_stats = [math.nan] * job.num_episode, [0], None
        except Exception as error:
            raise RolloutError("rank %d failed in %s: %s: %s" % (
                rank, describe_job(settings, evolution.optimizer, dataclasses.replace(job, index=index, count=1)),
                type(error).__name__, error)) from error
        rewards.append(tuple(float(reward) for reward in episode_rewards))
        steps.append(int(sum(episode_steps)))
        stats.append(observation_stats)
    return protocol.Result(job.generation, job.index, job.evaluation, tuple(rewards), tuple(steps),
                               time.perf_counter() - started_at, setup_s,
                               tuple(stats) if training and settings.obs_norm else None)


class RolloutError(RuntimeError):
    """An environment or policy failed on a worker; the message names rank, game and seed."""


class StopArrived(Exception):
    """Raised between two env steps of a worker's job when the master's Stop is in its inbox: the job is given up."""


def report_failure(channel, error):
    """On a worker: tell the master why this rank cannot go on, and let it end the job.

    The master ends it once the generation it may be saving is on disk, the traceback on its stdout and the one
    line on stderr; if it has not within FAILURE_GRACE_S (it is gone, or stuck), this rank ends it, saying both.
    """
    if isinstance(error, RolloutError):
        text = str(error)
    else:
        text = "rank %d of %d crashed: %s: %s" % (channel.rank, channel.size, type(error).__name__, error)
    details = traceback.format_exc()
    channel.send(protocol.Failure(text, details), protocol.MASTER_RANK)
    time.sleep(FAILURE_GRACE_S)
    print("%serror: %s" % (details, text), file=sys.stderr, flush=True)  # no master to show the traceback: here
    channel.abort(1)
