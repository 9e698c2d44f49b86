"""How reliably a recipe solves a task: the same train.py command over several seeds.

    python bench/solve_rate.py --seeds 0 1 2 3 4 -- cartpole_swingup -o cma -n 2 -t 16 \
        --cma_diagonal --sigma_init 0.5 --generations 400 --eval_steps 10 --target 900

Everything after `--` goes to train.py (add `-s` yourself and it is overridden per seed). For
each seed it prints the best evaluation, the generation it came from, the generations run and
the wall time, then how many seeds reached `--target` (when one is given).
"""

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import training.settings  # noqa: E402



def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("train_arguments", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    train_arguments = [argument for argument in args.train_arguments if argument != "--"]
    settings = training.settings.parse_settings(train_arguments)
    print("%6s %12s %12s %12s %10s" % ("seed", "best eval", "at gen", "generations", "wall s"))
    reached = 0
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as log_dir:
            command = [sys.executable, os.path.join(ROOT, "train.py")] + train_arguments + [
                "-s", str(seed), "--log_dir", log_dir, "--fresh"]
            started = time.monotonic()
            subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
            wall_s = time.monotonic() - started
            name = dataclasses.replace(settings, seed_start=seed).run_name
            with open(os.path.join(log_dir, name + ".hist.json")) as stream:
                history = json.load(stream)
            with open(os.path.join(log_dir, name + ".best.json")) as stream:
                best = json.load(stream)
        reached += settings.target is not None and best["score"] >= settings.target
        print("%6d %12.2f %12d %12d %10.0f" % (seed, best["score"], best["generation"], len(history["rows"]), wall_s),
              flush=True)
    if settings.target is not None:
        print("%d of %d seeds reached %s" % (reached, len(args.seeds), settings.target))
    return 0


if __name__ == "__main__":
    sys.exit(main())
