"""What a checkpoint costs: its size, the time to take and save it, the time to read it and take it back.

    python bench/checkpoint.py                    # CMA-ES and PEPG at 232 and 10,000 parameters
    python bench/checkpoint.py --sizes 232 --generations 10 1000

For each optimizer and size, after each number of generations (a sphere's fitness, population 32): the
data-only checkpoint train.py writes (JSON + raw arrays) beside the pickle it wrote before v3, both
holding the same Evolution. `take` is Evolution.state() (every generation does it), `save` the encoding
and an atomic write with fsync, `load` the read, the decoding and Evolution.from_state. Times are the
median of --repeats, in one run, so the two formats are measured on the same machine at the same moment.
"""

import argparse
import os
import pickle
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import training.evolution  # noqa: E402
import training.settings  # noqa: E402

POPSIZE = 32


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[232, 10000], help="parameter counts")
    parser.add_argument("--generations", type=int, nargs="+", default=[10, 300],
                        help="measure after each of these many generations")
    parser.add_argument("--optimizers", nargs="+", default=["cma", "pepg"])
    parser.add_argument("--repeats", type=int, default=5)
    return parser.parse_args()


def median_s(action, repeats):
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        action()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def measure(evolution, settings, game, directory, repeats):
    import run_files
    new_path, old_path = os.path.join(directory, "run.ckpt"), os.path.join(directory, "run.state.pkl")
    checkpoint = {"settings": {}, "rows": {"history": evolution.generation, "evaluations": 0}, "elapsed_s": 0.0}
    take_s = median_s(evolution.state, repeats)
    save_s = median_s(lambda: run_files.write_checkpoint(new_path, dict(checkpoint, evolution=evolution.state())),
                      repeats)
    old_save_s = median_s(lambda: run_files.write_atomically(old_path, pickle.dumps(
        dict(checkpoint, evolution=pickle.dumps(evolution, protocol=pickle.HIGHEST_PROTOCOL)),
        protocol=pickle.HIGHEST_PROTOCOL)), repeats)
    load_s = median_s(lambda: training.evolution.Evolution.from_state(settings, game, run_files.read_checkpoint(new_path)[
        "evolution"]), repeats)
    return {"new bytes": os.path.getsize(new_path), "old bytes": os.path.getsize(old_path), "take ms": take_s * 1e3,
            "save ms": save_s * 1e3, "old save ms": old_save_s * 1e3, "load ms": load_s * 1e3}


def main():
    args = parse_args()
    import dataclasses

    import numpy as np

    import config
    columns = ("new bytes", "old bytes", "take ms", "save ms", "old save ms", "load ms")
    print("%-6s %7s %6s " % ("opt", "params", "gens") + " ".join("%12s" % column for column in columns))
    with tempfile.TemporaryDirectory() as directory:
        for optimizer in args.optimizers:
            for num_params in args.sizes:
                settings = training.settings.Settings(game="bullet_racecar", optimizer=optimizer, num_worker=1,
                                          num_worker_trial=POPSIZE)
                base = config.get_game(settings.game)
                # A linear policy of one output: n - 1 weights and a bias.
                game = dataclasses.replace(base, input_size=num_params - 1, output_size=1, layers=(), time_factor=0,
                                           output_noise=(False, False, False), action_mode="raw")
                evolution = training.evolution.new_evolution(settings, game)
                assert evolution.optimizer.num_params == num_params, evolution.optimizer.num_params
                done = 0
                for generations in sorted(args.generations):
                    for _ in range(generations - done):
                        candidates = evolution.candidates()
                        evolution.conclude(-np.sum((candidates - 0.5) ** 2, axis=1), None, -1, False)
                    done = generations
                    figures = measure(evolution, settings, game, directory, args.repeats)
                    print("%-6s %7d %6d " % (optimizer, num_params, generations) + " ".join(
                        "%12.0f" % figures[column] if "bytes" in column else "%12.2f" % figures[column]
                        for column in columns), flush=True)


if __name__ == "__main__":
    main()
