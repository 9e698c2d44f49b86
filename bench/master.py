"""What the master (rank 0) costs per generation, as workers are added and as a run grows long.

    python bench/master.py                       # 8, 32, 64, 128 workers; then 3,000 trivial generations
    python bench/master.py --workers 64 --length_generations 500
    python bench/master.py --quick               # toy sizes, for the tests

The workers play bench/cpu_free_env.py's envs, which sleep instead of computing, so many more
ranks than cores can run and the CPU left over is the master's to use: what rank 0 spends is
then its own cost, not a share lost to the rollouts.

CPU section: for each worker count n, train.py runs `-n n -t 4` (population 4n) on
SleepingSteps-v0 (20 steps of 2 ms an episode). Rank 0 is found in /proc (PMI_RANK=0, or Open MPI's
OMPI_COMM_WORLD_RANK=0, in its environment, this bench's --log_dir on its command line), and its CPU time (every thread's, in
ns from /proc/PID/task/*/schedstat; utime+stime ticks where schedstat is missing) is read each
time a generation's progress line reaches stdout, from generation --cpu_from to --cpu_to. The
table gives the median of those per-generation differences (robust to another process's burst)
and their mean over the window, in ms, the median per candidate in microseconds, the wall time
of a generation, and the CPU all the workers used per generation: near the cores' capacity
(2,000 ms per second of wall time on 2 cores) the env is no longer free, and rank 0 waits for
its share of a core with the workers.

Every rank may run on every core. `--own_core` gives rank 0 a core of its own (its first allowed
CPU; the workers get the others), as a master has on a cluster whose workers run elsewhere: its
core is then idle between messages, and on this virtual machine each wake-up from an idle core
costs it far more CPU than on a busy one (bench/README.md). A machine with one CPU cannot pin, and says so.

Length section: 2 workers, `-t 4`, OneStep-v0 (an episode of one step, no sleep: a generation
is the trainer's own overhead) for --length_generations; from the run's .hist.json, the median
over --window generations of the wall time between successive generations' records (elapsed_s)
and of the master's own measure of a generation (duration_s), early (around --early) and at the
end, and the ratio of late to early; with rank 0's CPU per generation over the same windows
(sampled as each progress line arrives), which another process's load changes less than the
wall time.
"""

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import run_files  # noqa: E402

SLEEPING_GAME = "bench.cpu_free_env:SleepingSteps-v0"
TRIVIAL_GAME = "bench.cpu_free_env:OneStep-v0"
TRIALS = 4  # -t: candidates per worker per generation
LENGTH_WORKERS = 2
CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="*", default=[8, 32, 64, 128],
                        help="worker counts of the CPU section (none: skip it)")
    parser.add_argument("-o", "--optimizer", default="pepg", help="train.py's -o")
    parser.add_argument("--cpu_generations", type=int, default=40, help="generations of each CPU-section run")
    parser.add_argument("--cpu_from", type=int, default=10, help="first generation whose line starts the CPU window")
    parser.add_argument("--cpu_to", type=int, default=35, help="generation whose line ends the CPU window")
    parser.add_argument("--length_generations", type=int, default=3000, help="generations of the length run (0: skip)")
    parser.add_argument("--early", type=int, default=100, help="the early generation the end is compared with")
    parser.add_argument("--window", type=int, default=50, help="generations each median of the length run spans")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds one train.py run may take")
    parser.add_argument("--quick", action="store_true", help="toy sizes: 2 and 3 workers, 60 trivial generations")
    parser.add_argument("--own_core", action="store_true",
                        help="pin rank 0 to a CPU of its own and the workers to the others")
    args = parser.parse_args()
    if args.quick:
        args.workers, args.cpu_generations, args.cpu_from, args.cpu_to = [2, 3], 8, 2, 6
        args.length_generations, args.early, args.window = 60, 15, 10
    if not 0 <= args.cpu_from < args.cpu_to < args.cpu_generations:
        parser.error("need 0 <= --cpu_from < --cpu_to < --cpu_generations")
    length_fits = args.window <= args.early and args.early + args.window <= args.length_generations
    if args.length_generations and not length_fits:
        parser.error("need --window <= --early and --early + --window <= --length_generations")
    return args


def train_command(game, optimizer, workers, generations, log_dir, python=None):
    """train.py's command for one run, run by `python` (default: this one; bench/mpis.py gives each MPI's)."""
    return [python or sys.executable, os.path.join(ROOT, "train.py"), game, "-o", optimizer, "-n", str(workers),
            "-t", str(TRIALS), "--generations", str(generations), "--eval_steps", "0", "--log_dir", log_dir, "--fresh"]


def shown(command):
    """A train.py command as a user in the repository would type it."""
    return shlex.join(["python", os.path.relpath(command[1], ROOT)] + command[2:])


def start_train(command, timeout):
    """train.py running, its stdout a pipe to read lines from; it is stopped if it runs past `timeout`."""
    stderr = tempfile.TemporaryFile("w+")  # a file, not a pipe nobody reads while stdout is followed
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=stderr, text=True,
                               stdin=subprocess.DEVNULL)
    process.stderr_file, process.timed_out = stderr, False

    def stop():
        process.timed_out = True
        process.terminate()  # the launcher hands SIGTERM on to every rank

    process.watchdog = threading.Timer(timeout, stop)
    process.watchdog.start()
    return process


def finish_train(process):
    """Wait for `process` to end; SystemExit with its stderr if it failed or ran past its timeout."""
    process.communicate()
    process.watchdog.cancel()
    process.stderr_file.seek(0)
    stderr = process.stderr_file.read()
    process.stderr_file.close()
    if process.returncode != 0 or process.timed_out:
        raise SystemExit("train.py %s (status %d): %s\n%s" % ("ran past --timeout" if process.timed_out else "failed",
                                                              process.returncode, shlex.join(process.args), stderr))


def rank_pids(log_dir):
    """{rank: pid} of the MPI ranks of the run writing to `log_dir`."""
    needle = log_dir.encode()
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open("/proc/%s/cmdline" % entry, "rb") as stream:
                if needle not in stream.read():
                    continue
            with open("/proc/%s/environ" % entry, "rb") as stream:
                environment = stream.read().split(b"\0")
        except OSError:
            continue
        ranks = [variable.partition(b"=")[2] for variable in environment
                 if variable.startswith((b"PMI_RANK=", b"OMPI_COMM_WORLD_RANK="))]
        if ranks and ranks[0].isdigit():
            found[int(ranks[0])] = int(entry)
    return found


def cpu_seconds(pid):
    """CPU time `pid` has used, every thread's: ns-exact from schedstat, else utime+stime in clock ticks."""
    try:
        total_ns = 0
        for thread in os.listdir("/proc/%d/task" % pid):
            with open("/proc/%d/task/%s/schedstat" % (pid, thread)) as stream:
                total_ns += int(stream.read().split()[0])
        return total_ns / 1e9
    except (OSError, ValueError, IndexError):
        with open("/proc/%d/stat" % pid) as stream:
            fields = stream.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS_PER_S  # utime, stime (fields 14 and 15)


def progress_generation(line):
    """The generation of a progress line (`gen   12  ...`), else None."""
    words = line.split()
    return int(words[1]) if len(words) > 1 and words[0] == "gen" and words[1].isdigit() else None


def master_core_split():
    """({rank 0's CPU}, {the workers' CPUs}) of the CPUs this process may use, or None with fewer than 2."""
    cpus = sorted(os.sched_getaffinity(0))
    return ({cpus[0]}, set(cpus[1:])) if len(cpus) > 1 else None


def placement_text(split):
    """What `split` (master_core_split's) does, in words."""
    if split is None:
        return "one CPU only: rank 0 shares it with the workers"
    return "rank 0 on CPU %s, the workers on CPU %s" % tuple(",".join(map(str, sorted(cpus))) for cpus in split)


def pin(pid, cpus):
    """Every thread of `pid` onto `cpus` (threads it starts later inherit it); SystemExit if it did not hold."""
    for thread in os.listdir("/proc/%d/task" % pid):
        os.sched_setaffinity(int(thread), cpus)
    if os.sched_getaffinity(pid) != cpus:
        raise SystemExit("could not pin process %d to CPUs %s" % (pid, sorted(cpus)))


def pin_ranks(pids, split):
    """Rank 0 of `pids` ({rank: pid}) onto split[0], every other rank onto split[1] (master_core_split's)."""
    for rank, pid in pids.items():
        pin(pid, split[0] if rank == 0 else split[1])


def follow(process, log_dir, ranks, generations, workers_at=(), core_split=None):
    """Read `process`'s stdout to its end; when the progress line of one of `generations` arrives, sample
    rank 0's CPU s and the time, and at those of `workers_at` the CPU s of the `ranks` - 1 workers in all.
    With `core_split` ({rank 0's CPUs}, {the workers' CPUs}), the ranks are pinned there as soon as all
    have started (before the first generation's line).

    Returns ({generation: (rank 0's CPU s, monotonic s)}, {generation: workers' CPU s})."""
    samples, workers_cpu_s, pids = {}, {}, {}
    pinned = core_split is None
    for line in process.stdout:
        generation = progress_generation(line)
        if not pinned and len(pids) < ranks:
            pids = rank_pids(log_dir)
        if not pinned and len(pids) == ranks:
            try:
                pin_ranks(pids, core_split)
            except OSError:  # a rank has gone: the run failed, which finish_train reports
                break
            pinned = True
        if generation not in generations:
            continue
        if len(pids) < ranks:
            pids = rank_pids(log_dir)
        try:
            if 0 in pids:
                samples[generation] = (cpu_seconds(pids[0]), time.monotonic())
            if generation in workers_at and len(pids) == ranks:
                workers_cpu_s[generation] = sum(cpu_seconds(pid) for rank, pid in pids.items() if rank)
        except OSError:  # a rank has gone: the run failed, which finish_train reports
            break
    return samples, workers_cpu_s


def cpu_per_generation(samples, generations):
    """The median over `generations` of rank 0's CPU s between a generation's line and the one before."""
    return statistics.median(samples[g][0] - samples[g - 1][0] for g in generations
                             if g in samples and g - 1 in samples)


def measure_cpu(args, workers, log_dir, python=None):
    """Per generation from cpu_from to cpu_to: rank 0's CPU s (median, mean), the wall s, the workers' CPU s."""
    process = start_train(train_command(SLEEPING_GAME, args.optimizer, workers, args.cpu_generations, log_dir, python),
                          args.timeout)
    window = (args.cpu_from, args.cpu_to)
    samples, workers_cpu_s = follow(process, log_dir, workers + 1, range(args.cpu_from, args.cpu_to + 1), window,
                                    master_core_split() if args.own_core else None)
    finish_train(process)
    if not all(generation in samples and generation in workers_cpu_s for generation in window):
        raise SystemExit("the ranks of %s were not seen during generations %d-%d"
                         % (shlex.join(process.args), args.cpu_from, args.cpu_to))
    first, last = samples[args.cpu_from], samples[args.cpu_to]
    span = args.cpu_to - args.cpu_from
    return (cpu_per_generation(samples, range(args.cpu_from + 1, args.cpu_to + 1)), (last[0] - first[0]) / span,
            (last[1] - first[1]) / span, (workers_cpu_s[args.cpu_to] - workers_cpu_s[args.cpu_from]) / span)


def cpu_section(args, temporary):
    placement = placement_text(master_core_split()) if args.own_core else "every rank on every core"
    print("rank 0's CPU per generation, %s, -o %s -t %d, generations %d-%d of %d, %s"
          % (SLEEPING_GAME, args.optimizer, TRIALS, args.cpu_from, args.cpu_to, args.cpu_generations, placement))
    print("%8s %11s %12s %11s %14s %13s %20s" % ("workers", "population", "cpu ms/gen", "(mean ms)", "us/candidate",
                                                 "wall ms/gen", "workers' cpu ms/gen"))
    for workers in args.workers:
        log_dir = os.path.join(temporary, "cpu-%d" % workers)
        median_s, mean_s, wall_s, workers_s = measure_cpu(args, workers, log_dir)
        population = workers * TRIALS
        print("%8d %11d %12.2f %11.2f %14.1f %13.1f %20.1f" % (workers, population, 1e3 * median_s, 1e3 * mean_s,
                                                              1e6 * median_s / population, 1e3 * wall_s,
                                                              1e3 * workers_s), flush=True)
    print("command: %s" % shown(train_command(SLEEPING_GAME, args.optimizer, "N", args.cpu_generations, "DIR")))


def length_section(args, temporary):
    log_dir = os.path.join(temporary, "length")
    command = train_command(TRIVIAL_GAME, args.optimizer, LENGTH_WORKERS, args.length_generations, log_dir)
    windows = [("early", range(args.early - args.window // 2, args.early - args.window // 2 + args.window)),
               ("end", range(args.length_generations - args.window, args.length_generations))]
    process = start_train(command, args.timeout)
    samples, _ = follow(process, log_dir, LENGTH_WORKERS + 1,
                        {g for _, window in windows for g in range(window.start - 1, window.stop)})
    finish_train(process)
    name = run_files.run_name(TRIVIAL_GAME, args.optimizer, 1, LENGTH_WORKERS * TRIALS)
    with open(os.path.join(log_dir, name + ".hist.json")) as stream:
        history = json.load(stream)
    columns = history["columns"]
    elapsed = [row[columns.index("elapsed_s")] for row in history["rows"]]
    duration = [row[columns.index("duration_s")] for row in history["rows"]]
    if len(elapsed) != args.length_generations:
        raise SystemExit("%s recorded %d generations, not %d" % (shown(command), len(elapsed),
                                                                 args.length_generations))
    print("per-generation time, %s, -o %s -n %d -t %d, %d generations, medians over %d generations"
          % (TRIVIAL_GAME, args.optimizer, LENGTH_WORKERS, TRIALS, len(elapsed), args.window))
    print("%8s %14s %17s %16s %18s" % ("window", "generations", "elapsed ms/gen", "duration_s ms",
                                       "rank 0 cpu ms/gen"))
    figures = []
    for label, window in windows:
        figures.append((statistics.median(elapsed[g] - elapsed[g - 1] for g in window if g > 0),
                        statistics.median(duration[g] for g in window), cpu_per_generation(samples, window)))
        print("%8s %14s %17.2f %16.2f %18.2f" % (label, "%d-%d" % (window.start, window.stop - 1),
                                                 *(1e3 * figure for figure in figures[-1])))
    print("%8s %14s %17.2f %16.2f %18.2f" % ("ratio", "end/early", *(late / early for early, late in zip(*figures))))
    print("command: %s" % shown(command).replace(log_dir, "DIR"))


def main():
    args = parse_args()
    print("command: %s" % shlex.join(["python", "bench/master.py"] + sys.argv[1:]), flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-master-") as temporary:
        if args.workers:
            cpu_section(args, temporary)
        if args.length_generations:
            print()
            length_section(args, temporary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
