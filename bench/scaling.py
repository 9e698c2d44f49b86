"""Parallel efficiency and overhead of train.py, measured from real runs' hist.json.

    python bench/scaling.py                      # bullet_ant: 1 vs 2 workers; racecar and ant overhead
    python bench/scaling.py --generations 6 --games bullet_ant

For each game it trains the same population (16) with 1 worker and with 2 workers and prints
the generation throughput of each and their ratio (the issue asks for at least 1.8x on 2 cores).
Both runs have the same history, so generation g is the same work in each: the speed-up is the
median over generations of one[g] / two[g]. With --repeats R the pair of runs is repeated
R times, alternating, and the range of the R speed-ups is printed too (the machine is shared:
a burst of someone else's load hits one run of a pair, and shows as spread between repeats).
For each run it prints what share of a generation went to the master's optimizer (ask and
tell), to synchronisation (the fitness vector's way to every replica, their updates and the
next jobs' arrival: optimizer plus communication on the critical path), and the workers' idle
time in all (synchronisation plus the tail of a generation, when one worker finishes its last
episode before another). Generation 0 (environment start-up) is left out.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def train(game, num_worker, num_worker_trial, generations, log_dir, extra=(), python=None):
    """The columns of one run's history but generation 0; run by `python` (default: this one)."""
    command = [python or sys.executable, os.path.join(ROOT, "train.py"), game, "--recipe", "0", "-o", "cma", "-n", str(num_worker),
               "-t", str(num_worker_trial), "--generations", str(generations), "--eval_steps", "1000000",
               "--log_dir", log_dir, "--fresh"] + list(extra)
    subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    name = "%s.cma.1.%d" % (game, num_worker * num_worker_trial)
    with open(os.path.join(log_dir, name + ".hist.json")) as stream:
        history = json.load(stream)
    columns = history["columns"]
    rows = history["rows"][1:]
    return {column: np.array([row[columns.index(column)] for row in rows], dtype=float)
            for column in ("duration_s", "optimizer_s", "sync_s", "worker_busy", "steps")}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", nargs="+", default=["bullet_ant", "bullet_racecar"])
    parser.add_argument("--generations", type=int, default=8)
    parser.add_argument("--population", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=1, help="pairs of runs per game, alternating")
    args = parser.parse_args()
    print("%-16s %8s %12s %10s %9s %14s %12s %7s %7s" % (
        "game", "workers", "s/generation", "steps/s", "speed-up", "(of repeats)", "optimizer %", "sync %", "idle %"))
    for game in args.games:
        runs = {1: [], 2: []}
        with tempfile.TemporaryDirectory() as log_dir:
            for _ in range(args.repeats):
                runs[1].append(train(game, 1, args.population, args.generations, os.path.join(log_dir, "one")))
                runs[2].append(train(game, 2, args.population // 2, args.generations, os.path.join(log_dir, "two")))
        speed_ups = [float(np.median(one["duration_s"] / two["duration_s"])) for one, two in zip(runs[1], runs[2])]
        for workers in (1, 2):
            duration_s = np.concatenate([run["duration_s"] for run in runs[workers]])
            total_s = float(np.sum(duration_s))
            steps_per_s = float(sum(np.sum(run["steps"]) for run in runs[workers]) / total_s)
            optimizer_share = 100 * float(sum(np.sum(run["optimizer_s"]) for run in runs[workers]) / total_s)
            sync_share = 100 * float(sum(np.sum(run["sync_s"]) for run in runs[workers]) / total_s)
            idle_share = 100 * (1 - float(np.mean(np.concatenate([run["worker_busy"] for run in runs[workers]]))))
            speed_up, spread = (1.0, "") if workers == 1 else (
                float(np.median(speed_ups)), "%.2f-%.2f" % (min(speed_ups), max(speed_ups)))
            print("%-16s %8d %12.3f %10.0f %9.2f %14s %12.2f %7.2f %7.2f"
                  % (game, workers, float(np.median(duration_s)), steps_per_s, speed_up, spread, optimizer_share,
                     sync_share, idle_share), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
