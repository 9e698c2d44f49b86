"""What the master (rank 0) and the workers say to each other, and waiting without burning a core.

Every rank keeps an identical replica of the optimizer (training/evolution.py), so candidates
never travel: a Job names a range of candidates by index (one, or several when episodes are
short), a Result returns their rewards and step counts, and a Conclude carries the generation's
fitness vector so each replica applies the same update.
The bytes a worker receives per generation are O(popsize), whatever the number of parameters.
Replicas agree bit for bit on one numpy/BLAS build; where machines differ, a worker whose
candidates' digest disagrees with the master's gets the master's state (Resync) instead.

MPI's blocking waits spin at 100% CPU; with more ranks than cores that steals time from the
ranks doing rollouts, so every wait here polls, sleeping between looks (PollPace: 0.1 ms at first,
backing off by a quarter a look to 4 ms; when only the last of the messages awaited holds anything
up, as when the master has given out every job of a generation, to a share of the wait so far).
"""

import pickle
import sys
import time
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

MASTER_RANK = 0
HEARTBEAT_S = 1.0  # a worker running a job (and the master, to a worker waiting) says it is alive this often
UNREACHABLE_S = 3 * HEARTBEAT_S  # silent this long while it should speak: a rank no message may be sent to
ABORT_DRAIN_S = 0.5
POLL_SLEEP_MIN_S = 0.0001
POLL_SLEEP_MAX_S = 0.004  # bounds the latency a message can wait unseen
POLL_SLEEP_GROWTH = 1.25
# MPICH brings arrived messages into view one every other look: in a burst of results rank 0's looks go found, empty,
# found, empty (1,730 of 1,752 gaps at 64 workers held one empty look, the longest 4). So an empty look right after one
# that found does not mean the inbox is empty: a wait looks again this many times before it sleeps. Each empty look
# costs CPU (an MPI progress pass over every peer), so no more than the longest gap seen.
LOOKS_AFTER_FOUND = 4
import collections

import mpi.rank


class PollPace:
    """How long a rank sleeps between empty looks. Each empty look sleeps a quarter longer than the last,
    up to POLL_SLEEP_MAX_S, so a message that comes waits unseen at most about a fifth of the time waited
    (doubling would allow half), and a long wait looks only 250 times a second. A look that finds
    something halves the sleep, and the LOOKS_AFTER_FOUND empty looks after it do not sleep. One pace
    kept across the waits of a stream of messages (the master gathering results) follows how often
    they come, rather than starting over at 0.1 ms after each: a sleep costs about 20 microseconds of
    CPU here, a look that finds nothing under one."""

    def __init__(self):
        self.sleep_s = POLL_SLEEP_MIN_S
        self.looks_before_sleep = 0
        self.unhurried_since = None  # see unhurried()
        self.unhurried_share = self.unhurried_max_s = self.unhurried_expected_s = 0.0
        self.quiet_s = self.quiet_max_s = 0.0

    def found(self):
        self.looks_before_sleep = LOOKS_AFTER_FOUND
        if self.unhurried_since is None:
            self.sleep_s = max(POLL_SLEEP_MIN_S, self.sleep_s / 2)

    def sleep(self):
        quiet_sleep_s = self.quiet_sleep_s()
        if quiet_sleep_s:
            time.sleep(quiet_sleep_s)
            self.sleep_s = max(self.sleep_s, self.ceiling_s())  # then on at the unhurried pace, not from its start
            return
        ceiling_s = self.ceiling_s()
        time.sleep(min(self.sleep_s, ceiling_s))
        self.sleep_s = min(ceiling_s, self.sleep_s * POLL_SLEEP_GROWTH)

    def ceiling_s(self):
        if self.unhurried_since is None:
            return POLL_SLEEP_MAX_S
        expected_s = max(time.monotonic() - self.unhurried_since, self.unhurried_expected_s)
        return max(POLL_SLEEP_MIN_S, min(self.unhurried_max_s, self.unhurried_share * expected_s))

    def quiet_sleep_s(self):
        """While an unhurried wait is in its quiet stretch (see unhurried()), half the time left in it, up to
        `quiet_max_s`; 0 once that is no longer than the unhurried ceiling, or with no stretch."""
        if self.unhurried_since is None or not self.quiet_s:
            return 0.0
        left_s = self.unhurried_since + self.quiet_s - time.monotonic()
        half_s = min(self.quiet_max_s, left_s / 2)
        return half_s if half_s > self.ceiling_s() else 0.0

    def unhurried(self, since, share, max_s, expected_s=0.0, quiet_s=0.0, quiet_max_s=0.0):
        """Until hurried(): only the last of the messages awaited holds anything up, so the sleeps may grow to
        `share` of the wait (the time since `since`, or `expected_s` if longer), up to `max_s`, and keep their
        length when a message comes: the last message waits unseen at most about that share of the wait.
        `quiet_s`: the last message is not expected before `since` + `quiet_s`; until then each sleep is half
        the time left to it (up to `quiet_max_s`), so a long wait wakes a few times rather than once a share."""
        self.unhurried_since, self.unhurried_share, self.unhurried_max_s = since, share, max_s
        self.unhurried_expected_s = expected_s
        self.quiet_s, self.quiet_max_s = quiet_s, quiet_max_s

    def hurried(self):
        """Back to the usual pace: each message may hold something up."""
        self.unhurried_since = None
        self.sleep_s = min(self.sleep_s, POLL_SLEEP_MAX_S)


def wait_for(look, between_looks=None, pace=None):
    """The first value other than None that `look()` returns, sleeping between empty looks as `pace`
    (a PollPace; a new one if None) says; `between_looks()` runs before each sleep (it may raise).

    The one way any rank waits: for a message, for its sends to leave, for workers to stop.
    """
    pace = PollPace() if pace is None else pace
    while True:
        found = look()
        if found is not None:
            pace.found()
            return found
        if pace.looks_before_sleep > 0:
            pace.looks_before_sleep -= 1
            continue
        if between_looks is not None:
            between_looks()
        pace.sleep()


@dataclass
class Start:
    """Master to worker, once: the run's settings and the replicated state to begin from (Evolution.state())."""
    settings: Any
    evolution_state: dict


@dataclass
class ResyncRequest:
    """Worker to master: my replica's candidates differ from yours (`generation`); send me your state."""
    generation: int


@dataclass
class Resync:
    """Master to worker: the replicated state at the start of `generation` (Evolution.state())."""
    generation: int
    evolution_state: dict


@dataclass
class Job:
    """Evaluate `count` candidates of `generation`, from candidate `index` on (or, if `evaluation`, the
    distribution mean on `count` evaluation episodes from episode `index` on).

    Several candidates travel in one Job when episodes are short (the master's dispatcher sizes them), so
    the master's cost per candidate stays small; each candidate's episodes are seeded from the run
    seed and its own index (training/jobs.py), so how candidates are batched never changes a result.
    `state_digest` is the master's digest of the generation's candidates and mean: a worker whose
    replica disagrees asks to be resynchronised before it evaluates anything.
    """
    generation: int
    index: int
    count: int
    num_episode: int
    evaluation: bool
    max_len: int
    state_digest: str

    def split(self, count):
        """(the first `count` candidates as a Job, the rest as a Job or None)."""
        if count >= self.count:
            return self, None
        # Built directly: dataclasses.replace costs several microseconds, and the master splits every job it gives.
        # A field added to Job must be added here (tests/test_train.py fails until it is).
        first = Job(self.generation, self.index, count, self.num_episode, self.evaluation, self.max_len,
                    self.state_digest)
        rest = Job(self.generation, self.index + count, self.count - count, self.num_episode, self.evaluation,
                   self.max_len, self.state_digest)
        return first, rest


@dataclass
class Result:
    """A Job's outcome, candidate by candidate from `index` on (plain floats and ints: they unpickle
    several times faster than arrays)."""
    generation: int
    index: int
    evaluation: bool
    episode_rewards: tuple  # a tuple of floats per candidate, one an episode
    steps: tuple  # each candidate's steps, its episodes together
    rollout_s: float  # the whole job's
    setup_s: float  # from receiving the last Conclude to starting this job (replica update, waiting); else 0
    observation_stats: Any = None  # each candidate's model.ObservationStats (training jobs, when normalising)


@dataclass
class Conclude:
    """End of a generation: every replica applies the same update."""
    generation: int
    fitness: np.ndarray
    eval_score: Optional[float]
    episode_cap: int
    observation_stats: Any = None  # the generation's statistics, summed by candidate: O(observation size)


@dataclass
class Heartbeat:
    """Worker to master, while a job runs and nothing else was sent for HEARTBEAT_S: I am alive and stepping.
    Master to worker, while the worker waits for the others: I am here."""


@dataclass
class Ready:
    """Worker to master, once: my environment is built (the master's silence clock restarts)."""


@dataclass
class Failure:
    """Worker to master: I failed and will do nothing more; `text` says where, in one line, `details` how (the
    traceback, which the master puts in its output, not on stderr, where that line stands alone)."""
    text: str
    details: str = ""


@dataclass
class Stop:
    reason: str


class Channel:
    """Point-to-point messages over a communicator, polled with sleeps rather than spinning."""

    def __init__(self, comm):
        from mpi4py import MPI  # only ranks load MPI; the launcher process must not initialise it

        self._any_source, self._any_tag = MPI.ANY_SOURCE, MPI.ANY_TAG
        self.comm = comm
        self.rank = comm.Get_rank()
        self.size = comm.Get_size()
        self._status = MPI.Status()
        self._unfinished_sends = []
        self._test_all = MPI.Request.Testall
        self._unfinished_after_look = 16
        self.bytes_received = 0
        self.last_sent_at = self.last_received_at = time.monotonic()

    def send(self, message, destination):
        self.send_to_each(message, (destination,))

    def send_to_each(self, message, destinations):
        """The same message to every rank of `destinations`, pickled once."""
        # Sent as pickled bytes so the receiver can count what reached it (bench/traffic.py).
        payload = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        for destination in destinations:
            self._unfinished_sends.append(self.comm.isend(payload, dest=destination))
        # Finished sends are dropped when the list has doubled since the last look, so a send costs
        # O(1) however many are in flight (a master with 100 workers has hundreds).
        if len(self._unfinished_sends) >= 2 * self._unfinished_after_look:
            self._unfinished_sends = [request for request in self._unfinished_sends if not request.Test()]
            self._unfinished_after_look = max(16, len(self._unfinished_sends))
        self.last_sent_at = time.monotonic()

    def poll(self, source=None):
        """(source rank, message) if one has arrived (from `source`, or anyone), else None."""
        source = self._any_source if source is None else source
        matched = self.comm.improbe(source=source, tag=self._any_tag, status=self._status)
        if matched is None:
            return None
        sender = self._status.Get_source()
        payload = matched.recv()
        self.bytes_received += len(payload)
        self.last_received_at = time.monotonic()
        return sender, pickle.loads(payload)

    def receive(self, source=None):
        """Wait for the next message (from `source`, or anyone)."""
        return wait_for(lambda: self.poll(source))

    def sending(self):
        """True while a message sent has not left this rank (a rank that waits unhurried would hold it up)."""
        if self._unfinished_sends and self._test_all(self._unfinished_sends):
            self._unfinished_sends = []
        return bool(self._unfinished_sends)

    def flush(self):
        """Wait until every message sent has left this rank."""
        wait_for(lambda: None if self.sending() else True)

    def abort(self, status=1):
        """End every rank of the job now (mpiexec kills the others): for a failure no rank can recover from.
        What this rank printed is given a moment to leave (mpiexec's proxy dies with the job)."""
        sys.stdout.flush()
        sys.stderr.flush()
        time.sleep(ABORT_DRAIN_S)
        mpi.rank.ending_on_purpose()
        self.comm.Abort(status)


def print_ranks_per_host(comm):
    """Collective over `comm`: rank 0 prints one line, how many ranks run on each host, in rank order
    of the hosts (`ranks per host: h1 2, h2 2, h3 1`), and returns {rank: host}; other ranks return None.
    The wait polls, sleeping, rather than spinning."""
    from mpi4py import MPI

    width = 256
    name = np.zeros(width, dtype=np.uint8)
    encoded = MPI.Get_processor_name().encode()[:width]
    name[:len(encoded)] = np.frombuffer(encoded, dtype=np.uint8)
    rank, size = comm.Get_rank(), comm.Get_size()
    names = np.zeros((size, width), dtype=np.uint8) if rank == 0 else None
    request = comm.Igather(name, names, root=0)
    wait_for(lambda: True if request.Test() else None)
    if rank != 0:
        return None
    hosts = {index: bytes(row).rstrip(b"\0").decode(errors="replace") for index, row in enumerate(names)}
    counts = collections.Counter(hosts.values())
    print("ranks per host: %s" % ", ".join("%s %d" % item for item in counts.items()), flush=True)
    print("MPI: %s" % (mpi.rank.named_library(MPI.Get_library_version(), mpi.rank.LIBRARY_NAMES) or "unknown"),
          flush=True)
    return hosts
