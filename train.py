"""Train a feed-forward policy with an evolution strategy, on one machine or many, over MPI.

    python train.py bullet_racecar -o cma -n 8 -t 4            # starts 8 workers + 1 master itself
    mpirun -np 9 python train.py bullet_racecar -o cma -n 8 -t 4

Rank 0 (the master, training/master.py) runs the generation loop and owns every file in log/; the
other ranks (training/worker.py) roll out candidates. Every rank holds the same replica of the
optimizer (training/evolution.py), so a candidate is named by its index and rebuilt where it is
evaluated; only fitness and step counts come back, and each generation ends with the fitness vector
sent to all. Episode seeds come from (run seed, generation, job, episode), never from the rank, so a
run is the same whatever the layout.

This file is the entry: start-up, the launcher (and its --restarts loop), and what a rank runs.
"""

import os

import cli

# From the first moment of the launcher or a rank, before the slower imports below: a Ctrl-C during start-up
# ends it with one line, never a traceback. Then a rank's own handling takes over.
if __name__ == "__main__":
    cli.stop_quietly_while_starting()

import mpi.rank

mpi.rank.handle_stop_signals_while_starting()

# Ranks fill the cores already; one BLAS thread each (set before numpy loads).
for _blas_threads_variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_blas_threads_variable, "1")

import signal
import sys
import traceback

import mpi.launch
import run_files
from mpi import protocol
from training import launcher
from training.checks import check_ranks_fit, check_settings, take_run_lock
from training.dispatcher import RunEndingError, stop_workers
from training.master import run_master
from training.settings import UsageError, parse_command
from training.worker import report_failure, run_worker


def main(argv=None):
    """The launcher (`python train.py ...`: start the ranks under mpiexec, and after a failure say which rank on
    which host died, what is saved and what continues; --restarts: continue by itself), or a rank."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not mpi.launch.needs_launch():
        return run_rank(argv)
    script = sys.argv[0] if sys.argv and os.path.basename(sys.argv[0]) == "train.py" else "train.py"
    command, restarted = argv, 0
    try:
        settings, _ = parse_command(argv)
        check_settings(settings)
        check_ranks_fit(settings)
        paths = run_files.run_paths(settings.log_dir, settings.run_name)
        while True:
            outcome = mpi.launch.LaunchOutcome()
            status = mpi.launch.run_under_mpiexec(settings.num_worker + 1,
                                                  [sys.executable, os.path.abspath(__file__)] + command,
                                                  hostfile=settings.hostfile, outcome=outcome)
            # Done (the master said it stopped), or a usage error the master put in one line. A job that ended with
            # status 0 but no word from the master was ended by the MPI (Open MPI's, on losing a host's daemon).
            if not outcome.gone and (status == 2 or status == 0 and outcome.stop_said):
                return status
            saved = launcher.saved_generations(paths["checkpoint"])
            if outcome.interrupted:  # the user's stop ended the job: mpiexec ended the other ranks, none died
                if not outcome.stop_said:  # rank 0 said nothing (a second Ctrl-C while starting)
                    print("stopped: interrupted; %s" % launcher.saved_and_next(paths, argv, script, saved), file=sys.stderr,
                          flush=True)
                return 128 + signal.SIGINT
            why = outcome.died() or outcome.lost() or ("the MPI job failed (mpiexec status %d%s)" % (
                status, "; %s" % outcome.hydra_exit if outcome.hydra_exit else ""))
            if saved and restarted < settings.restarts:
                restarted += 1
                command = launcher.resume_arguments(argv)
                print("restart %d of %d: %s; resuming after generation %d: %s" % (
                    restarted, settings.restarts, why, saved - 1, launcher.continue_command(argv, script)),
                    file=sys.stderr, flush=True)
                continue
            if outcome.died() or not outcome.errors:  # else the master's own error line said what is saved
                print("error: %s; %s" % (why, launcher.saved_and_next(paths, argv, script, saved)), file=sys.stderr, flush=True)
            return status or 1
    except (UsageError, mpi.launch.LaunchError) as error:
        print("error: %s" % cli.shortened(str(error)), file=sys.stderr)  # bounded, whatever a message quoted
        return 2
    except KeyboardInterrupt:
        print("stopped: interrupted while starting, before any generation", file=sys.stderr)
        return 130


def run_rank(argv):
    mpi.rank.keep_freed_memory()
    MPI = mpi.rank.start_mpi()
    comm = MPI.COMM_WORLD
    channel = protocol.Channel(comm)
    try:
        hosts = protocol.print_ranks_per_host(comm)  # every rank takes part; the master prints the line
        if channel.rank != protocol.MASTER_RANK:
            return run_worker(channel)
        try:
            settings, names_given = parse_command(argv)
            # The lock first: between it and the end of this process no other run touches these files.
            start = check_settings(settings, names_given, run_lock=take_run_lock(settings))
        except SystemExit as exit_request:  # argparse already printed why (or --help)
            stop_workers(channel, "usage error")
            return int(exit_request.code or 0)
        except UsageError as error:
            print("error: %s" % cli.shortened(str(error)), file=sys.stderr, flush=True)
            stop_workers(channel, "usage error")
            return 2
        if channel.size < 2:
            print("error: training needs at least 2 MPI ranks (a master and a worker): use -np 2 or more",
                  file=sys.stderr, flush=True)
            return 2
        return run_master(channel, start, hosts)
    except BaseException as error:
        # An uncaught exception on one rank would leave the others waiting forever: end the job.
        if channel.rank != protocol.MASTER_RANK:
            report_failure(channel, error)
        elif isinstance(error, RunEndingError):
            print("error: %s" % cli.shortened(str(error)), file=sys.stderr)
        else:
            print("error: rank %d of %d crashed:" % (channel.rank, channel.size), file=sys.stderr)
            traceback.print_exc(file=sys.stderr)
        sys.stderr.flush()
        channel.abort(1)
        return 1


if __name__ == "__main__":
    sys.exit(main())
