"""The master's side of the wire: handing out jobs and gathering their results (JobDispatcher), the errors that
end a run, what a generation's results sum up to, and stopping the workers."""

import collections
import dataclasses
import math
import time
from typing import Optional

import numpy as np

from mpi import protocol
import os
import sys

import mpi.rank
from training import sinks
from training.evolution import model_module
from training.jobs import BATCH_LIMIT_VARIABLE, describe_job


JOBS_AHEAD_PER_WORKER = 2  # a worker always has its next job queued, so no round trip is idle
# Short episodes travel several to a message (JobDispatcher.batch_size) so that rank 0's CPU on messages, about
# MESSAGE_COST_S a job and its result, stays under MASTER_LOAD_TARGET of its time (bench/README.md: batching).
MESSAGE_COST_S = 100e-6
MASTER_LOAD_TARGET = 0.01
STOP_GRACE_S = 10.0  # how long workers told to stop may take to answer: only an env stuck inside one step needs it
# Once every job is given, only the last result ends a generation: between looks the master sleeps up to this share
# of the generation so far (or of the last one, if longer), at most GATHER_SLEEP_MAX_S (bench/README.md: gathering).
GATHER_LATENCY_SHARE = 0.02
GATHER_SLEEP_MAX_S = 0.02
# ...and while the quickest of the last GATHER_QUIET_HISTORY gathers says no last result can come yet, it sleeps half
# the time left to that moment, at most GATHER_QUIET_SLEEP_MAX_S: a generation's wake-ups do not grow with its length.
# A gather that answered a resync request clears that history: a drifting worker must not wait on a sleeping master.
GATHER_QUIET_HISTORY = 3
GATHER_QUIET_SLEEP_MAX_S = 0.25
SILENCE_CHECK_S = 0.25  # how often the master compares every worker's clocks with the timeouts
MASTER_ABSENCE_S = 2.0  # a gap this long between the master's looks at its inbox: it was not running
INTERRUPTED = ("interrupted",)  # what a wait returns when a stop signal came first


class RunEndingError(RuntimeError):
    """The master must end the whole job; the message, one line, says why (any traceback is elsewhere)."""


class WorkerSilentError(RunEndingError):
    """A worker returned nothing for longer than --job_timeout; the message names its rank and job."""


class WorkerFailedError(RunEndingError):
    """A worker reported a Failure; the message is its one-line account (rank, game, episode seed)."""


def worker_failed(failure):
    """The WorkerFailedError of a worker's Failure, its traceback put on stdout first: stderr keeps the one line."""
    if failure.details:
        print("the traceback of the failure on the worker:\n%s" % failure.details.rstrip("\n"), flush=True)
    return WorkerFailedError(failure.text)


class WorkersBusyError(RunEndingError):
    """Workers told to stop did not, within STOP_GRACE_S: an episode that long, or a hung simulator."""


class JobDispatcher:
    """Hands jobs to whichever worker is free, so one slow episode does not stall a generation; when
    episodes are short and workers many, a job is a range of candidates (batch_size).

    Two clocks watch a worker that holds jobs (None: no limit): `silence_timeout` runs while it
    sends nothing at all, not even the heartbeat it sends every second while it steps (its host
    is unreachable, or it is stopped or stuck in C code); `job_timeout` runs while it returns no
    result although it may be stepping (an episode that never ends). Either ends the run.
    """

    def __init__(self, channel, worker_ranks, settings, optimizer, job_timeout=None, silence_timeout=None, hosts=None):
        self.channel = channel
        self.settings = settings  # the run's, and its optimizer (any replica):
        self.optimizer = optimizer  # a message about a job names its candidates' episode seeds
        self.worker_ranks = list(worker_ranks)
        self.job_timeout = job_timeout
        self.silence_timeout = silence_timeout
        self.hosts = hosts or {}  # rank: host name
        self.waiting = collections.deque()
        self.results = []
        self.expected = self.received = self.ungiven = 0  # candidates (or evaluation episodes) in all, back, not given
        self.candidate_s = {}  # evaluation (True/False): seconds a candidate of that kind took, last measured
        self.first_round_share = None
        self.batch_limit = int(os.environ.get(BATCH_LIMIT_VARIABLE) or 2**62)  # the tests' one-candidate runs
        self.poll_pace = protocol.PollPace()  # one for every wait for results, so it follows their rate
        self.generation_state = None
        self.started_at = time.monotonic()  # when the latest start() began handing out jobs
        self.last_gather_s = 0.0  # how long the last finished generation took from start() to its last result
        self.recent_gathers_s = collections.deque(maxlen=GATHER_QUIET_HISTORY)  # the same, of the last few, if quiet
        self.resyncs = 0
        self.handout = 0  # which start() a job came from: answers to an abandoned handout are dropped
        self.held = {rank: collections.deque() for rank in self.worker_ranks}  # (handout, job) given, not yet answered
        self.last_heard = {}  # rank: when it last answered, or was given work while it held none
        self.last_message = {}  # rank: when it last sent anything (a heartbeat too), or was given work while it held none
        self.last_sent = {rank: time.monotonic() for rank in self.worker_ranks}  # rank: when it was last sent anything
        self.last_look = self.last_scan = time.monotonic()  # when the master last looked, and scanned every clock
        self.master_absent_s = 0.0  # time the master itself was not running (stopped, starved) while waiting
        # Every evaluation of the mean, in a generation or at the stop, shows its progress from here, as results come.
        self.evaluation_progress = sinks.EvaluationProgress(mpi.rank.stdout_is_a_terminal())

    def start(self, jobs, generation_state):
        """Hand out `jobs`; `generation_state` (Evolution.state(), before its ask) answers resync requests."""
        self.generation_state = generation_state
        self.handout += 1
        self.started_at = time.monotonic()
        self.poll_pace.hurried()
        self.waiting = collections.deque(jobs)
        self.ungiven = self.expected = sum(job.count for job in jobs)
        self.results = []
        self.received = 0
        self.evaluation_progress.start(sum(job.count for job in jobs if job.evaluation))
        self.first_round_share = -(-self.ungiven // len(self.worker_ranks))  # every worker's first batch alike
        for _ in range(JOBS_AHEAD_PER_WORKER):
            for rank in self.worker_ranks:
                self._give(rank)
            self.first_round_share = None

    def batch_size(self, job):
        """How many candidates of `job` the next message carries: one until this kind of job's time per
        candidate is known; then enough that handing them out keeps rank 0 busy at most MASTER_LOAD_TARGET
        of the time (several when episodes are short and workers many), but never more than an even share of
        the generation, or later of what is left to give, so every worker gets work and the tail stays short."""
        candidate_s = self.candidate_s.get(job.evaluation)
        if candidate_s is None:
            return 1
        workers = len(self.worker_ranks)
        wanted = math.ceil(workers * MESSAGE_COST_S / (MASTER_LOAD_TARGET * max(candidate_s, 1e-9)))
        share = self.first_round_share or -(-self.ungiven // workers)
        return max(1, min(wanted, share, job.count, self.batch_limit))

    def _give(self, rank):
        if self.waiting and not self.unreachable(rank, time.monotonic()):
            job, rest = self.waiting[0].split(self.batch_size(self.waiting[0]))
            if rest is None:
                self.waiting.popleft()
            else:
                self.waiting[0] = rest
            self.ungiven -= job.count
            if not self.held[rank]:
                self.last_heard[rank] = self.last_message[rank] = time.monotonic()
            self.held[rank].append((self.handout, job))
            if job.evaluation:
                self.evaluation_progress.given()
            self.channel.send(job, rank)
            self.last_sent[rank] = time.monotonic()

    def finish(self, interrupted):
        """Every job's Results (a message per batch of candidates), or None if `interrupted()` turned true first."""
        try:
            return self._gather(interrupted)
        finally:
            self.evaluation_progress.end()  # however the gather ended, before anything else is printed

    def _gather(self, interrupted):
        resyncs_before = self.resyncs
        while self.received < self.expected:
            if not self.waiting and self.poll_pace.unhurried_since is None and not self.channel.sending():
                quiet_s = min(self.recent_gathers_s) if len(self.recent_gathers_s) == GATHER_QUIET_HISTORY else 0.0
                self.poll_pace.unhurried(self.started_at, GATHER_LATENCY_SHARE, GATHER_SLEEP_MAX_S,
                                         self.last_gather_s, quiet_s, GATHER_QUIET_SLEEP_MAX_S)
            arrived = protocol.wait_for(lambda: INTERRUPTED if interrupted() else self.channel.poll(),
                                            self._check_silence, self.poll_pace)
            if arrived is INTERRUPTED:
                return None
            rank, message = arrived
            self.last_message[rank] = time.monotonic()
            if isinstance(message, protocol.Heartbeat):
                continue
            self.last_heard[rank] = self.last_message[rank]
            if isinstance(message, protocol.Failure):
                raise worker_failed(message)
            if isinstance(message, protocol.Ready):
                continue
            if isinstance(message, protocol.ResyncRequest):
                self.channel.send(protocol.Resync(message.generation, self.generation_state), rank)
                self.resyncs += 1
                continue
            handout, _ = self.held[rank].popleft()  # a worker answers its jobs in the order given
            if handout == self.handout:  # else the answer to a job of a handout interrupted() abandoned
                self.results.append(message)
                self.received += len(message.episode_rewards)
                self.candidate_s[message.evaluation] = message.rollout_s / max(1, len(message.episode_rewards))
                if message.evaluation:
                    self.evaluation_progress.add(len(message.episode_rewards))
            self._give(rank)
        self.last_gather_s = time.monotonic() - self.started_at
        if self.resyncs == resyncs_before:
            self.recent_gathers_s.append(self.last_gather_s)
        else:  # a drifting replica waited on the master's answer: no quiet stretch until the gathers are quiet again
            self.recent_gathers_s.clear()
        return self.results

    def unreachable(self, rank, now):
        """True if `rank` holds jobs and has sent nothing, not even a heartbeat, for UNREACHABLE_S: sending to a
        peer whose connection UCX has dropped can crash this process, so such a rank is sent nothing more."""
        return bool(self.held[rank]) and now - self.last_message.get(rank, now) > protocol.UNREACHABLE_S

    def unreachable_ranks(self):
        now = time.monotonic()
        return {rank for rank in self.worker_ranks if self.unreachable(rank, now)}

    def _check_silence(self):
        """Between the master's looks at its inbox: notice its own absence, and every SILENCE_CHECK_S look at
        each worker's clocks (a scan of every rank on every empty look would cost more than the looks)."""
        now = time.monotonic()
        # The master looks every few milliseconds; a longer gap means it was not running (SIGSTOP, a
        # suspended laptop, a starved core), and the workers' answers may be waiting unread: not their silence.
        gap = now - self.last_look
        self.last_look = now
        if gap > MASTER_ABSENCE_S:
            self.master_absent_s += gap
            for clock in (self.last_heard, self.last_message):
                for rank in clock:
                    clock[rank] += gap
            print("note: the master was not running for %.0f s (stopped or starved of CPU); the workers' silence "
                  "clock excludes that time" % gap, file=sys.stderr, flush=True)
        if now - self.last_scan < SILENCE_CHECK_S:
            return
        self.last_scan = now
        self.evaluation_progress.tick()  # the time left counts down between an evaluation's results too
        for rank, sent_at in self.last_sent.items():  # a worker waiting for the others hears it is not forgotten
            if now - sent_at > protocol.HEARTBEAT_S and not self.unreachable(rank, now):
                self.channel.send(protocol.Heartbeat(), rank)
                self.last_sent[rank] = now
        for rank, held in self.held.items():
            if held and self.silence_timeout is not None and now - self.last_message[rank] > self.silence_timeout:
                host = self.hosts.get(rank, "?")
                cause = ("it is stuck (stopped, or its environment hung inside C code)"
                         if host == self.hosts.get(protocol.MASTER_RANK) else  # no partition within a host
                         "the host is unreachable (a network partition or a lost node) or the rank is stuck")
                raise WorkerSilentError("rank %d on host %s has sent nothing, not even its heartbeat, for %.0f s: %s "
                                        "(--silence_timeout)" % (rank, host, now - self.last_message[rank], cause))
            if held and self.job_timeout is not None and now - self.last_heard[rank] > self.job_timeout:
                stepping = now - self.last_message[rank] < 3 * protocol.HEARTBEAT_S
                raise WorkerSilentError(
                    "rank %d has returned nothing for %.0f s in %s (%s): %s (raise --job_timeout if its episodes "
                    "take that long)" % (
                        rank, now - self.last_heard[rank], describe_job(self.settings, self.optimizer, held[0][1]),
                        "its heartbeat says it still steps" if stepping else "not even its heartbeat",
                        "its episode may never end" if stepping else "its environment may hang"))


@dataclasses.dataclass
class GenerationResults:
    """What a generation's results add up to, every part in candidate (or episode) order."""
    fitness: np.ndarray
    train_steps: int
    eval_steps: int
    episode_cap: int
    eval_rewards: Optional[np.ndarray]
    observation_stats: object  # model.ObservationStats, or None when observations are not normalised


def summarise(settings, results):
    """Fitness per candidate, the evaluation and the observation statistics from a generation's results."""
    episode_rewards = np.empty((settings.popsize, settings.num_episode))
    train_steps = np.zeros(settings.popsize, dtype=np.int64)
    stats_by_candidate = {}
    for result in results:
        if result.evaluation:
            continue
        end = result.index + len(result.episode_rewards)
        episode_rewards[result.index:end] = result.episode_rewards
        train_steps[result.index:end] = result.steps
        if result.observation_stats is not None:
            # None for a candidate whose physics went NaN: its observations are not counted
            stats_by_candidate.update((index, stats) for index, stats in enumerate(result.observation_stats, result.index)
                                      if stats is not None)
    # Row by row, as np.mean and np.min of each candidate's own rewards would give.
    fitness = episode_rewards.min(axis=1) if settings.batch_mode == "min" else episode_rewards.mean(axis=1)
    if not np.isfinite(fitness).any():
        print("warning: every candidate of this generation gave non-finite rewards; the distribution is left as "
              "it was", file=sys.stderr, flush=True)
    elif not np.isfinite(fitness).all():
        print("warning: %d candidate(s) of this generation gave non-finite rewards; they rank last"
              % np.count_nonzero(~np.isfinite(fitness)), file=sys.stderr, flush=True)
    mean_episode_steps = train_steps.sum() / (settings.popsize * settings.num_episode)
    episode_cap = 2 * int(mean_episode_steps + 1.0) if settings.cap_time else -1
    observation_stats = None
    for index in sorted(stats_by_candidate):  # a fixed order, so the sums are the same for every layout
        if observation_stats is None:
            observation_stats = model_module().ObservationStats(stats_by_candidate[index].total.size)
        observation_stats.add(stats_by_candidate[index])
    eval_steps = sum(sum(result.steps) for result in results if result.evaluation)
    return GenerationResults(fitness, int(train_steps.sum()), eval_steps, episode_cap, evaluation_rewards(results),
                             observation_stats)


def evaluation_rewards(results):
    """The evaluation episodes' rewards by episode index (whatever order they arrived in), or None if none."""
    rewards = {}
    for result in results:
        if result.evaluation:
            rewards.update(enumerate((episode[0] for episode in result.episode_rewards), result.index))
    return np.array([rewards[index] for index in sorted(rewards)]) if rewards else None


def describe_ranks(ranks, hosts):
    """`rank 3 on host h2 is`, `ranks 3 on host h2, 4 on host h3 are`."""
    hosts = hosts or {}
    named = ", ".join("%d on host %s" % (rank, hosts.get(rank, "?")) for rank in sorted(ranks))
    return "rank%s %s %s" % ("s" if len(ranks) > 1 else "", named, "are" if len(ranks) > 1 else "is")


def stop_workers(channel, reason, grace_s=STOP_GRACE_S):
    """Tell every worker to stop and wait until each has: a rank that exits early makes mpiexec kill the rest.

    A worker sees the Stop between two steps of its episode (STOP_LOOK_S); one whose env is stuck inside a step
    for `grace_s` ends the job (WorkersBusyError), since all that matters is already saved.
    """
    worker_ranks = set(range(1, channel.size))
    channel.send_to_each(protocol.Stop(reason), sorted(worker_ranks))
    deadline = time.monotonic() + grace_s

    def check_deadline():
        if time.monotonic() > deadline:
            raise WorkersBusyError(
                "rank%s %s still in an episode %.0f s after being told to stop; ending the job"
                % ("s" if len(worker_ranks) > 1 else "", ", ".join(map(str, sorted(worker_ranks))), grace_s))

    while worker_ranks:
        rank, message = protocol.wait_for(channel.poll, check_deadline)
        if isinstance(message, protocol.Failure):
            raise worker_failed(message)
        if isinstance(message, protocol.Stop):  # results still in flight are dropped
            worker_ranks.discard(rank)
    channel.flush()
