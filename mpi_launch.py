"""Starting the MPI job: decide whether this process is a rank or the launcher, and launch.

`python train.py ...` and `mpirun python train.py ...` (one rank) both re-run the same
command under `mpiexec -n N`, so the user never has to know how many ranks to ask for;
`mpirun -np K python train.py ...` with K >= 2 uses the K ranks it was given.
"""

import os
import shutil
import signal
import subprocess
import sys

# Variables an MPI launcher sets in each rank's environment (MPICH/Hydra, Open MPI, PMIx, Slurm).
_WORLD_SIZE_VARIABLES = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE")
_RANK_VARIABLES = ("PMI_RANK", "OMPI_COMM_WORLD_RANK", "PMIX_RANK")
_LAUNCHER_VARIABLE_PREFIXES = ("PMI_", "PMIX_", "OMPI_", "MPI_LOCAL", "HYDRA_", "HYDI_")


class LaunchError(RuntimeError):
    """MPI cannot be started; the message says what to install or set."""


def _first_number_in_environment(names):
    """The value of the first of `names` set to a whole number in the environment, else None."""
    for name in names:
        value = os.environ.get(name)
        if value and value.isdigit():
            return int(value)
    return None


def launcher_world_size():
    """The number of ranks an MPI launcher started this process among, or 0 outside MPI."""
    return _first_number_in_environment(_WORLD_SIZE_VARIABLES) or 0


def launcher_rank():
    """This process's rank as its MPI launcher's environment gives it, or None outside MPI."""
    return _first_number_in_environment(_RANK_VARIABLES)


def handle_stop_signals_while_starting():
    """In an MPI rank, from its first moment until the generation loop takes over: workers
    ignore SIGINT/SIGTERM for good, and rank 0 ends at once with one line, no traceback (mpiexec
    then ends the other ranks). Outside MPI nothing changes."""
    rank = launcher_rank()
    if rank is None:
        return
    if rank != 0:
        leave_stop_signals_to_the_master()
        return
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _stop_while_starting)


def _stop_while_starting(_signum, _frame):
    """Rank 0, before its loop: end the whole job. A plain exit would leave the workers waiting
    for it; mpiexec ends them when a rank aborts or is killed."""
    os.write(2, b"stopped: interrupted while starting, before any generation\n")
    mpi = sys.modules.get("mpi4py.MPI")  # imported means initialised
    if mpi is not None:
        mpi.COMM_WORLD.Abort(130)
    os.kill(os.getpid(), signal.SIGKILL)


def leave_stop_signals_to_the_master():
    """Workers ignore SIGINT and SIGTERM (mpiexec forwards them to every rank): rank 0 alone
    decides when the run stops, saves, and tells them."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)


def needs_launch():
    """True when this process must start the MPI job itself rather than take part in one."""
    return launcher_world_size() <= 1


def find_mpiexec():
    """The mpiexec beside the running python (the mpich wheel puts it there), else on PATH."""
    beside_python = os.path.join(os.path.dirname(sys.executable), "mpiexec")
    if os.access(beside_python, os.X_OK):
        return beside_python
    for name in ("mpiexec", "mpirun"):
        found = shutil.which(name)
        if found:
            return found
    raise LaunchError(
        "no mpiexec found beside %s or on PATH: run `pip install -r requirements.txt` "
        "(the mpich wheel provides it)" % sys.executable)


def rank_environment():
    """This process's environment minus an outer launcher's variables, plus one BLAS thread."""
    env = {key: value for key, value in os.environ.items()
           if not key.startswith(_LAUNCHER_VARIABLE_PREFIXES)}
    # Ranks already fill the cores; a multi-threaded BLAS in each would oversubscribe them.
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(name, "1")
    return env


def _terminate_with_parent():
    """In the child, before exec: if the launcher dies (even by SIGKILL), mpiexec gets SIGTERM (Linux)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: the run survives its launcher, as under a plain mpiexec


def run_under_mpiexec(num_ranks, command):
    """Run `command` as `num_ranks` MPI ranks and return its exit status.

    The child runs in its own session so a terminal's Ctrl-C reaches mpiexec once, through
    us; mpiexec forwards SIGINT and SIGTERM to every rank, where the master saves and stops.
    """
    argv = [find_mpiexec(), "-n", str(num_ranks)] + list(command)
    # stdin: mpiexec would hand ours to rank 0, swallowing what a calling shell loop reads next.
    child = subprocess.Popen(argv, env=rank_environment(), start_new_session=True, stdin=subprocess.DEVNULL,
                             preexec_fn=_terminate_with_parent)

    def forward(signum, _frame):
        child.send_signal(signum)

    previous = {signum: signal.signal(signum, forward) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        while True:
            try:
                return child.wait()
            except InterruptedError:
                continue
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
