"""Where rank 0's CPU goes in a generation: its time per phase, over a whole run.

    python bench/master_phases.py --workers 64            # 64 sleeping workers, population 256, 40 generations
    python bench/master_phases.py --workers 8 --generations 20
    python bench/master_phases.py --workers 64 --own_core  # rank 0 pinned alone, as bench/master.py --own_core

Starts `mpiexec -n WORKERS+1` on this file with train.py's arguments for bench/master.py's
CPU section (SleepingSteps-v0, `-t 4`). In rank 0 only, before train.py runs, a few of its
functions are wrapped so each call's process CPU time (time.process_time) is added to its phase;
at exit rank 0 prints each phase's CPU ms per generation and its calls per generation. Phases
nest (`finish` holds `poll`, `sleep` and `give`; `ask` counts every call, cached or not), and the
wrapping itself costs about a microsecond a call, so the figures say where the time goes rather
than add up to bench/master.py's total.
"""

import argparse
import atexit
import collections
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHASES = (  # (module, owner, function, phase)
    ("training.evolution", "Evolution", "candidates", "ask"),
    ("training.evolution", "Evolution", "state_digest", "digest"),
    ("training.evolution", "Evolution", "conclude", "conclude (tell)"),
    ("training.dispatcher", "JobDispatcher", "start", "start (first jobs)"),
    ("training.dispatcher", "JobDispatcher", "finish", "finish (results)"),
    ("training.dispatcher", "JobDispatcher", "_give", "give"),
    ("training.dispatcher", "JobDispatcher", "_check_silence", "check_silence"),
    ("mpi.protocol", "PollPace", "sleep", "sleep"),
    ("mpi.protocol", "Channel", "poll", "poll"),
    # the generation loop looks these two up in training.master, where they are called
    ("training.master", None, "finish_generation", "finish_generation (files)"),
    ("training.master", None, "summarise", "summarise"),
)


def time_phases():
    """Wrap PHASES' functions to sum their CPU time; print the table when the process exits."""
    import importlib

    spent, calls = collections.Counter(), collections.Counter()

    def timed(function, phase):
        def wrapper(*args, **kwargs):
            started = time.process_time()
            try:
                return function(*args, **kwargs)
            finally:
                spent[phase] += time.process_time() - started
                calls[phase] += 1
        return wrapper

    for module_name, owner_name, function_name, phase in PHASES:
        module = importlib.import_module(module_name)
        owner = getattr(module, owner_name) if owner_name else module
        setattr(owner, function_name, timed(getattr(owner, function_name), phase))

    def report():
        generations = calls["conclude (tell)"]
        if not generations:
            return
        print("rank 0, CPU per generation over %d generations:" % generations, file=sys.stderr)
        print("%28s %10s %12s" % ("phase", "ms/gen", "calls/gen"), file=sys.stderr)
        for phase, seconds in spent.most_common():
            print("%28s %10.3f %12.1f" % (phase, 1e3 * seconds / generations, calls[phase] / generations),
                  file=sys.stderr)

    atexit.register(report)


def rank_main(argv):
    sys.path.insert(0, ROOT)
    os.chdir(ROOT)
    import train

    if os.environ.get("PMI_RANK") == "0":
        time_phases()
    return train.main(argv)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=64)
    parser.add_argument("--generations", type=int, default=40)
    parser.add_argument("-o", "--optimizer", default="pepg")
    parser.add_argument("--own_core", action="store_true",
                        help="pin rank 0 to a CPU of its own and the workers to the others, once all have started")
    args = parser.parse_args()
    mpiexec = os.path.join(os.path.dirname(sys.executable), "mpiexec")
    with tempfile.TemporaryDirectory(prefix="bench-phases-") as log_dir:
        command = [mpiexec if os.path.exists(mpiexec) else "mpiexec", "-n", str(args.workers + 1), sys.executable,
                   os.path.abspath(__file__), "--rank", "bench.cpu_free_env:SleepingSteps-v0", "-o", args.optimizer,
                   "-n", str(args.workers), "-t", "4", "--generations", str(args.generations), "--eval_steps", "0",
                   "--log_dir", log_dir, "--fresh"]
        stderr = tempfile.TemporaryFile("w+")
        process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr, text=True)
        if args.own_core:
            pin_when_started(log_dir, args.workers + 1, process)
        process.wait()
        stderr.seek(0)
        output = stderr.read()
    table = output[output.find("rank 0, CPU per generation"):]
    print(table if "rank 0, CPU" in table else output, end="")
    return process.returncode


def pin_when_started(log_dir, ranks, process):
    """bench/master.py's core split for the ranks of the run writing to `log_dir`, as soon as all have started."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import master

    split = master.master_core_split()
    if split is not None:
        pids = {}
        while len(pids) < ranks and process.poll() is None:
            time.sleep(0.05)
            pids = master.rank_pids(log_dir)
        try:
            master.pin_ranks(pids, split)
        except OSError:  # a rank is gone: the run ended or failed, which its output says
            pids = {}
        if len(pids) < ranks:
            print("the ranks were not pinned: the run ended before all of them had started", flush=True)
            return
    print(master.placement_text(split), flush=True)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--rank"]:
        sys.exit(rank_main(sys.argv[2:]))
    sys.exit(main())
