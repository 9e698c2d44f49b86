"""How well a recipe learns on a budget of environment steps, seed by seed, with its learning curve.

    python bench/learning.py bullet_hopper --steps 1500000 --seeds 0 1 -- -n 2 -t 16
    python bench/learning.py bullet_ant --steps 5000000 --seeds 0 1 --png docs/ant_learning.png -- -n 2 -t 16

Everything after `--` goes to train.py (the game's recipe fills in what is not given; `-s`,
`--steps`, `--log_dir` are set here). Each seed trains over real MPI ranks until `--steps`
training steps, then the final mean parameters (`.json`) and, if there is one, the best
evaluated (`.best.json`) are replayed on `--episodes` fresh episodes (seeds never used in
training) with the environment's own reward. Prints per seed: the replayed means, the training
steps, the wall time and the training steps per second; then the mean over seeds. The PNG
shows the evaluations of the mean (and the population's mean fitness) against training steps.

`--resume` continues each seed's run from its checkpoint under `--out` (a run stopped by Ctrl-C, or one
taken on to a larger `--steps`) instead of starting it over; the wall time printed is then this call's.
"""

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import run_files  # noqa: E402
import training.settings  # noqa: E402


REPLAY_SEED = 1_000_003  # model.py --seed for the replays: episodes no training job played


def replay_mean(game_name, path, episodes):
    """Mean (and std) of the env's own reward over `episodes` fresh deterministic episodes."""
    import model

    game = model.get_game(game_name)
    loaded = model.load_param_file(path, game)
    env = model.make_env(loaded.game)
    try:
        rewards, _ = model.simulate(loaded.policy(), env, num_episode=episodes, seed=REPLAY_SEED, train_mode=False)
    finally:
        env.close()
    return float(np.mean(rewards)), float(np.std(rewards))


def read_rows(path):
    with open(path) as stream:
        table = json.load(stream)
    return [dict(zip(table["columns"], row)) for row in table["rows"]]


def plot_curves(curves, finals, game_name, png_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(7, 4.2))
    for seed, (history, evaluations) in curves.items():
        steps_by_generation = {row["generation"]: row["train_steps_total"] for row in history}
        line, = axes.plot([row["train_steps_total"] for row in history], [row["fitness_mean"] for row in history],
                          linewidth=0.8, alpha=0.45)
        # The evaluation at a stop is of the mean after the last generation: generation + 1 in the history.
        axes.plot([steps_by_generation.get(row["generation"], history[-1]["train_steps_total"]) for row in evaluations],
                  [row["eval_score"] for row in evaluations], color=line.get_color(), linewidth=1.8,
                  marker="o", markersize=2.5, label="seed %d: evaluation of the mean" % seed)
        axes.plot([history[-1]["train_steps_total"]], [finals[seed]], color=line.get_color(), marker="*",
                  markersize=11, linestyle="none")
    axes.set_xlabel("training environment steps")
    axes.set_ylabel("episode return")
    axes.set_title("%s (star: final mean on fresh episodes; thin: population's mean training fitness)" % game_name,
                   fontsize=9)
    finish_figure(figure, axes, png_path, legend_size=8)


def finish_figure(figure, axes, png_path, legend_size):
    """Grid, legend and layout of a curve figure, written whole to `png_path` (a temporary file, then renamed)."""
    import matplotlib.pyplot as plt

    axes.grid(alpha=0.3)
    axes.legend(fontsize=legend_size)
    figure.tight_layout()
    temporary = png_path + ".tmp.png"
    figure.savefig(temporary, dpi=110)
    os.replace(temporary, png_path)
    plt.close(figure)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("game")
    parser.add_argument("--steps", type=int, required=True, help="training environment steps per seed")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--episodes", type=int, default=20, help="fresh episodes per replay")
    parser.add_argument("--out", default=os.path.join(ROOT, "log", "learning"), help="where the runs' logs go")
    parser.add_argument("--png", help="learning-curve PNG (default: OUT/GAME.learning.png)")
    parser.add_argument("--resume", action="store_true", help="continue each seed's run from its checkpoint in OUT")
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    args = parser.parse_args(argv[:split])
    train_arguments = [args.game] + argv[split + 1:]
    settings = training.settings.parse_settings(train_arguments + ["--steps", str(args.steps)])
    print("%s: %s" % (args.game, " ".join(train_arguments[1:]) or "(the game's recipe and defaults)"), flush=True)
    print("%5s %12s %12s %12s %10s %10s" % ("seed", "final mean", "best file", "train steps", "wall s", "steps/s"),
          flush=True)
    curves, finals = {}, {}
    for seed in args.seeds:
        log_dir = os.path.join(args.out, "%s.seed%d" % (args.game, seed))
        command = [sys.executable, os.path.join(ROOT, "train.py")] + train_arguments + [
            "-s", str(seed), "--steps", str(args.steps), "--log_dir", log_dir, "--resume" if args.resume else "--fresh"]
        started = time.monotonic()
        subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        wall_s = time.monotonic() - started
        paths = run_files.run_paths(log_dir, dataclasses.replace(settings, seed_start=seed).run_name)
        history, evaluations = read_rows(paths["history"]), read_rows(paths["evaluations"])
        curves[seed] = (history, evaluations)
        final_mean, _ = replay_mean(args.game, paths["current"], args.episodes)
        best = "%12.1f" % replay_mean(args.game, paths["best"], args.episodes)[0] if os.path.exists(
            paths["best"]) else "%12s" % "-"
        finals[seed] = final_mean
        train_steps = history[-1]["train_steps_total"]
        print("%5d %12.1f %s %12d %10.0f %10.0f" % (seed, final_mean, best, train_steps, wall_s, train_steps / wall_s),
              flush=True)
    print("final mean over %d episodes, mean of %d seeds: %.1f (min %.1f)"
          % (args.episodes, len(finals), float(np.mean(list(finals.values()))), float(np.min(list(finals.values())))))
    png_path = args.png or os.path.join(args.out, "%s.learning.png" % args.game)
    os.makedirs(os.path.dirname(os.path.abspath(png_path)), exist_ok=True)
    plot_curves(curves, finals, args.game, png_path)
    print("learning curves: %s" % png_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
