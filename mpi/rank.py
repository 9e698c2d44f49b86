"""A rank's own process: stop signals from its first moment, the watcher that names a rank which dies, MPI's
start, and keeping freed memory for the next generation."""

import atexit
import ctypes
import dataclasses
import os
import re
import shlex
import signal
import subprocess
import sys

import cli


# Variables an MPI launcher sets in each rank's environment (MPICH/Hydra, Open MPI, PMIx, Slurm).
_WORLD_SIZE_VARIABLES = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE")
_RANK_VARIABLES = ("PMI_RANK", "OMPI_COMM_WORLD_RANK", "PMIX_RANK")
# What stops a run: SIGINT (Ctrl-C), SIGTERM, and SIGUSR1, which the launcher sends from the second on.
LATER_STOP_SIGNAL = signal.SIGUSR1
STOP_SIGNALS = cli.STOP_SIGNALS + (LATER_STOP_SIGNAL,)


def _first_number_in_environment(names):
    """The value of the first of `names` set to a whole number in the environment, else None."""
    for name in names:
        value = os.environ.get(name)
        if value and value.isdigit():
            return int(value)
    return None


def launcher_world_size():
    """The number of ranks an MPI launcher started this process among, or 0 outside MPI. srun's PMIx (`--mpi=pmix`)
    names the rank but not the size: that is the job step's number of tasks."""
    size = _first_number_in_environment(_WORLD_SIZE_VARIABLES)
    if size is None and "PMIX_RANK" in os.environ:
        size = _first_number_in_environment(("SLURM_STEP_NUM_TASKS", "SLURM_NTASKS"))
    return size or 0


def launcher_rank():
    """This process's rank as its MPI launcher's environment gives it, or None outside MPI."""
    return _first_number_in_environment(_RANK_VARIABLES)


def handle_stop_signals_while_starting():
    """In an MPI rank, from its first moment until the generation loop takes over: workers ignore SIGINT/SIGTERM
    for good, and rank 0 ends at once with one line, no traceback (mpiexec then ends the other ranks). Under
    train.py's own launcher each rank then says so (RANK_TAKES_STOPS_LINE), and the launcher holds a stop
    signal back until every rank has. Outside MPI nothing changes."""
    rank = launcher_rank()
    if rank is None:
        return
    watched = launcher_world_size() >= 2 and os.environ.get(WATCH_VARIABLE) == "1"
    if watched:
        watch_this_rank(rank)
    if rank != 0:
        leave_stop_signals_to_the_master()
    else:
        for signum in STOP_SIGNALS:
            signal.signal(signum, _stop_while_starting)
    if watched:
        os.write(2, RANK_TAKES_STOPS_NOTE.format(rank=rank).encode())


def _stop_while_starting(_signum, _frame):
    """Rank 0, before its loop: end the whole job. A plain exit would leave the workers waiting
    for it; mpiexec ends them when a rank aborts or is killed."""
    os.write(2, b"stopped: interrupted while starting, before any generation\n")
    ending_on_purpose()
    mpi = sys.modules.get("mpi4py.MPI")  # imported means initialised
    if mpi is not None:
        mpi.COMM_WORLD.Abort(130)
    os.kill(os.getpid(), signal.SIGKILL)


# Set by the launcher in its ranks' environment: each rank starts a watcher (watch_this_rank), whose notes
# only the launcher reads. Under a plain mpirun nobody would read them: no watcher is started.
WATCH_VARIABLE = "TRAIN_WATCH_RANKS"
# Set by the launcher in its ranks' environment to 1 when its stdout is a terminal: theirs is a pipe through mpiexec.
TERMINAL_VARIABLE = "TRAIN_STDOUT_IS_A_TERMINAL"


def stdout_is_a_terminal():
    """True when what this rank prints reaches a terminal (through the launcher, which says so), not a file."""
    return os.environ.get(TERMINAL_VARIABLE) == "1" or _is_a_terminal(sys.stdout)


def _is_a_terminal(stream):
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # None, or closed
        return False


# What a rank started by the launcher prints once its stop signals are in place; the launcher reads it in mpiexec's
# output, and shows none of it.
RANK_TAKES_STOPS_NOTE = "note: rank {rank} takes stop signals\n"
RANK_TAKES_STOPS_LINE = re.compile(r"note: rank (?P<rank>[0-9]+) takes stop signals")
# What a rank's watcher prints when the rank is gone without a word; the launcher reads it in mpiexec's output.
RANK_GONE_LINE = re.compile(r"note: rank (?P<rank>[0-9]+) \(pid (?P<pid>[0-9]+)\) on host (?P<host>\S+) ended without a "
                            r"word.*?(?: at (?P<at>[0-9]+\.[0-9]+))?$")


def rank_gone(line):
    """(rank, host, pid, when its watcher saw it go or None) if `line` is a watcher's note, else None."""
    gone = RANK_GONE_LINE.search(line)
    if gone is None:
        return None
    return (int(gone.group("rank")), gone.group("host"), int(gone.group("pid")),
            None if gone.group("at") is None else float(gone.group("at")))


# "PID:FD": the write end of the pipe to the watcher of process PID. The process keeps it in its environment,
# not in this module: train.py may run as __main__ and be imported as train, and one watcher serves both.
WATCHER_PIPE_VARIABLE = "TRAIN_RANK_WATCHER_PIPE"


def watch_this_rank(rank):
    """Start a watcher beside this rank: a tiny shell that holds the read end of a pipe and, when the rank
    is gone without saying goodbye (killed by a signal, the OOM killer, a crash in C code), prints one
    line naming the rank, its pid and host. Its output goes where the rank's does, through mpiexec to
    the launcher, which shows none of them. When mpiexec cleans up after a death it kills the other ranks,
    whose watchers then speak too, later: each note says when its watcher saw its rank go (the clock's
    seconds), and the earliest names the rank that died, whatever order mpiexec forwards them in. Started before MPI
    starts (a fork after MPI_Init is not safe); a normal exit says goodbye (atexit), see ending_on_purpose."""
    if _watcher_pipe() is not None:
        return
    read_end, write_end = os.pipe()
    line = "note: rank %d (pid %d) on host %s ended without a word: killed (kill -9, the OOM killer) or crashed " \
           "inside C code" % (rank, os.getpid(), os.uname().nodename)
    script = ("trap '' INT TERM HUP USR1 USR2 PIPE; read -r word; [ \"$word\" = bye ] || "
              "echo %s \"at $(date +%%s.%%N 2>/dev/null)\" >&2" % shlex.quote(line))
    try:
        # A session of its own: mpiexec's cleanup kills the ranks' process groups, and would take the
        # watcher of the rank that died first with it before it could speak.
        subprocess.Popen(["/bin/sh", "-c", script], stdin=read_end, stdout=subprocess.DEVNULL, close_fds=True,
                         start_new_session=True)
    except OSError:
        return  # no /bin/sh: the rank runs unwatched
    finally:
        os.close(read_end)
    os.environ[WATCHER_PIPE_VARIABLE] = "%d:%d" % (os.getpid(), write_end)
    atexit.register(ending_on_purpose)


def _watcher_pipe():
    """The write end of the pipe to this process's watcher, or None (none started, or the variable was inherited
    from a parent process)."""
    pid, _, handle = os.environ.get(WATCHER_PIPE_VARIABLE, "").partition(":")
    return int(handle) if pid == str(os.getpid()) and handle.isdigit() else None


def ending_on_purpose():
    """Tell this rank's watcher that the rank ends by its own decision (a normal exit, or an abort after it
    printed why): it then prints nothing. Call it before os._exit or MPI_Abort."""
    handle = _watcher_pipe()
    if handle is None:
        return
    del os.environ[WATCHER_PIPE_VARIABLE]
    try:
        os.write(handle, b"bye\n")
        os.close(handle)
    except OSError:
        pass


def leave_stop_signals_to_the_master():
    """Workers ignore SIGINT, SIGTERM and SIGUSR1 (mpiexec forwards them to every rank): rank 0
    alone decides when the run stops, saves, and tells them."""
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)


def start_mpi():
    """mpi4py's MPI module, with MPI started. In a Slurm job step MPICH joins the ranks through libfabric
    (MPIR_CVAR_CH4_NETMOD=ofi, unless the user chose a network module) instead of UCX. Slurm's pmi2 plugin
    takes each PMI-1 request from a single read of at most 1024 bytes, while MPICH publishes each rank's UCX
    address in `put` lines that can be longer: 511 bytes a line, hex-coded, after a header of about 60, the
    address padded to several kilobytes with whatever the heap held there. When a line outgrows the read,
    Slurm parses its two parts as two requests ("mpi/pmi2: value not properly terminated") and the ranks
    abort or wait in MPI_Init for ever. libfabric's address is a 16-byte socket address: the longest request
    is then 65 bytes (cluster/slurm_check.sh measures it). MPICH's PMI-2 client, whose requests carry their
    length, does not start with the mpich wheel (MPIR_CVAR_PMI_VERSION=2 fails in MPIR_pmi_init)."""
    if "SLURM_STEP_ID" in os.environ:
        os.environ.setdefault("MPIR_CVAR_CH4_NETMOD", "ofi")
    from mpi4py import MPI
    return MPI


@dataclasses.dataclass(frozen=True)
class MpiLibrary:
    """Which MPI a library or a launcher belongs to: `family` ("MPICH", "Open MPI", "Intel MPI") and version."""
    family: str
    version: str = ""

    def __str__(self):
        return ("%s %s" % (self.family, self.version)).strip()


# How each MPI names itself in MPI_Get_library_version's text.
LIBRARY_NAMES = ((re.compile(r"Open MPI v([0-9][^\s,]*)"), "Open MPI"),
                  (re.compile(r"MPICH Version:\s*([0-9]\S*)"), "MPICH"),
                  (re.compile(r"Intel\(R\) MPI Library ([0-9][^\s,]*)"), "Intel MPI"))
def named_library(text, names):
    """The MpiLibrary the first of `names` ((pattern, family) pairs) finds in `text`; None if none does."""
    for pattern, family in names:
        found = pattern.search(text)
        if found:
            return MpiLibrary(family, found.group(1))
    return None


def mpi_library():
    """The MPI library mpi4py loads in this process, read without starting MPI (MPI_Get_library_version may be
    called before MPI_Init); None if it says nothing this knows."""
    import mpi4py

    mpi4py.rc.initialize = mpi4py.rc.finalize = False  # the launcher never starts MPI itself
    from mpi4py import MPI

    return named_library(MPI.Get_library_version(), LIBRARY_NAMES)


# glibc's mallopt parameters (malloc.h) and the largest mmap threshold it accepts on 64-bit.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3

RANK_MMAP_THRESHOLD_BYTES = 32 << 20
RANK_TRIM_THRESHOLD_BYTES = 64 << 20


def keep_freed_memory():
    """Have this rank's allocator reuse the memory numpy frees instead of handing it back to the system.

    Every generation each rank allocates and frees arrays of the population's size (256 x 641 floats are
    1.3 MB): its noise, its candidates and the update's temporaries. glibc serves such blocks with mmap and
    returns them on free, or trims them off the heap's top, so each new array is mapped again and faults in
    page by page. With blocks up to 32 MB taken from the heap and up to 64 MB of free heap kept (the values
    glibc's own adaptive rule ends at), the same pages serve every generation: in bench/master.py at 64
    workers rank 0's CPU a candidate fell by about a sixth and the workers' CPU by as much (bench/README.md). The
    values computed are the same to the bit. Not glibc (no mallopt): nothing changes."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, RANK_MMAP_THRESHOLD_BYTES)) and \
        bool(mallopt(_M_TRIM_THRESHOLD, RANK_TRIM_THRESHOLD_BYTES))
