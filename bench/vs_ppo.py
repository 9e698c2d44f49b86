"""ES against PPO on the clock: train.py over real MPI ranks and Stable-Baselines3's PPO with RL Zoo's tuned
settings, on the same machine, for the same wall-clock budget, both scored on the same fresh episodes.

    python bench/vs_ppo.py bullet_hopper --seconds 1100 --png docs/vs_ppo_hopper.png -- -n 2 -t 16
    python bench/vs_ppo.py bullet_ant --seconds 1800 --png docs/vs_ppo_ant.png -- -n 2 -t 64

Everything after `--` goes to train.py (the game's recipe fills in the rest; `-s`, `--time_limit`,
`--log_dir` are set here, and `--eval_episodes` defaults to `--episodes`). PPO runs in a venv of its own,
`--ppo_python` (default `.venv-ppo/bin/python`; make it with
`python3 -m venv .venv-ppo && .venv-ppo/bin/pip install -r bench/requirements-ppo.txt`), on the game's
env exactly as train.py builds it (`model.make_env`), with RL Zoo's hyperparameters for that gym id
(`RL_ZOO_PPO`, below): 16 envs stepped in one process, observations and rewards normalised
(VecNormalize), gSDE, 256-256 ReLU networks, torch on `--ppo_threads` threads.

The clocks: ES's is train.py's own (`elapsed_s` of its evaluations: training and its periodic evaluations
together, MPI start-up not counted); PPO's counts its training only (`learn` from its start, paused while
it is evaluated, every `--ppo_eval_every` seconds). The comparison is therefore tilted towards PPO by ES's
evaluation time. Every evaluation is the mean of `--episodes` episodes with deterministic actions (PPO's
mean action, through the normalisation's statistics of that moment; ES's mean parameters); at the end both
final policies replay the same `--episodes` fresh episodes (seeds no training job used).

Prints each system's cores, training steps, seconds and final replay; the first time each reached each
`--thresholds` score; when ES reached PPO's last evaluation; and draws score against seconds in `--png`.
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
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import config  # noqa: E402
import learning  # noqa: E402  (bench/learning.py: its replay and table reading)
import run_files  # noqa: E402
import training.settings  # noqa: E402

# RL Baselines3 Zoo's tuned PPO settings (hyperparams/ppo.yml) for the pybullet envs, by gym id. "lin_X" is a
# value falling linearly from X to 0 over n_timesteps, as the zoo's schedules do; the budget here is the clock,
# so a run stopped early keeps the schedule of the zoo's whole run.
_PYBULLET_PPO = {
    "normalize": True, "n_envs": 16, "n_timesteps": 2_000_000, "batch_size": 128, "n_steps": 512, "gamma": 0.99,
    "gae_lambda": 0.9, "n_epochs": 20, "ent_coef": 0.0, "sde_sample_freq": 4, "max_grad_norm": 0.5,
    "vf_coef": 0.5, "learning_rate": 3e-5, "use_sde": True, "clip_range": 0.4,
    "policy": {"log_std_init": -2.0, "ortho_init": False, "activation": "relu", "pi": [256, 256], "vf": [256, 256]},
}
RL_ZOO_PPO = {
    "HopperBulletEnv-v0": dict(_PYBULLET_PPO, clip_range="lin_0.4"),
    "AntBulletEnv-v0": dict(_PYBULLET_PPO, policy=dict(_PYBULLET_PPO["policy"], log_std_init=-1.0)),
}
DEFAULT_PPO_PYTHON = os.path.join(ROOT, ".venv-ppo", "bin", "python")


@dataclasses.dataclass
class Curve:
    """One system's evaluations: (seconds on its clock, training steps, mean score) in order, and its end."""
    name: str
    cores: str
    points: list
    train_steps: int
    seconds: float
    final: float = float("nan")
    final_std: float = float("nan")

    def first_reaching(self, score):
        """Seconds of the first evaluation at or above `score`, or None."""
        return next((seconds for seconds, _, value in self.points if value >= score), None)


# ---- PPO, in the PPO venv -------------------------------------------------------------------------------

def zoo_schedule(value):
    """The zoo's value or "lin_X" schedule as SB3 takes it: a number, or a function of the progress left."""
    if isinstance(value, str) and value.startswith("lin_"):
        start = float(value[len("lin_"):])
        return lambda progress_remaining: progress_remaining * start
    return value


class DeterministicPPO:
    """PPO's policy as model.simulate plays a policy: its mean action on the observation normalised with the
    statistics of this moment."""

    def __init__(self, agent, normalisation):
        self.agent, self.normalisation = agent, normalisation

    def get_action(self, obs, t, rng, deterministic):
        return self.agent.predict(self.normalisation.normalize_obs(obs), deterministic=True)[0]


def ppo_evaluate(agent, normalisation, env, episodes, seed):
    """Mean and std of the env's own reward over `episodes` episodes, seeded and played by model.simulate as the
    ES side's replays are."""
    import model

    returns, _ = model.simulate(DeterministicPPO(agent, normalisation), env, num_episode=episodes, seed=seed,
                                train_mode=False)
    return float(np.mean(returns)), float(np.std(returns))


def run_ppo(args):
    """Train PPO for `args.seconds` of training time, evaluating every `args.ppo_eval_every` s; one JSON line
    per evaluation to `args.curve`, then the final replay's line."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import model

    torch.set_num_threads(args.ppo_threads)
    game = model.get_game(args.game)
    zoo = RL_ZOO_PPO[game.env_id]
    venv = make_vec_env(lambda: model.make_env(game), n_envs=zoo["n_envs"], seed=args.seed)
    normalisation = VecNormalize(venv, gamma=zoo["gamma"]) if zoo["normalize"] else None
    policy_kwargs = dict(log_std_init=zoo["policy"]["log_std_init"], ortho_init=zoo["policy"]["ortho_init"],
                         activation_fn={"relu": torch.nn.ReLU}[zoo["policy"]["activation"]],
                         net_arch=dict(pi=zoo["policy"]["pi"], vf=zoo["policy"]["vf"]))
    agent = PPO("MlpPolicy", normalisation or venv, learning_rate=zoo_schedule(zoo["learning_rate"]),
                n_steps=zoo["n_steps"], batch_size=zoo["batch_size"], n_epochs=zoo["n_epochs"], gamma=zoo["gamma"],
                gae_lambda=zoo["gae_lambda"], clip_range=zoo_schedule(zoo["clip_range"]), ent_coef=zoo["ent_coef"],
                vf_coef=zoo["vf_coef"], max_grad_norm=zoo["max_grad_norm"], use_sde=zoo["use_sde"],
                sde_sample_freq=zoo["sde_sample_freq"], policy_kwargs=policy_kwargs, seed=args.seed, device="cpu",
                verbose=0)
    eval_env = model.make_env(game)
    curve = open(args.curve, "w")  # closed at the end; a row per line, flushed, so a stopped run keeps its rows

    def write(row):
        curve.write(json.dumps(row) + "\n")
        curve.flush()

    class Clock(BaseCallback):
        """Stops learn() after the budget of training seconds; evaluates on a pause of the clock."""

        def _on_training_start(self):
            self.training_s, self.since = 0.0, time.monotonic()
            self.next_eval_s = args.ppo_eval_every

        def _on_step(self):
            self.training_s += time.monotonic() - self.since
            if self.training_s >= self.next_eval_s or self.training_s >= args.seconds:
                score, std = ppo_evaluate(self.model, normalisation, eval_env, args.episodes, args.eval_seed)
                write({"seconds": self.training_s, "steps": self.num_timesteps, "score": score, "std": std})
                self.next_eval_s += args.ppo_eval_every
            self.since = time.monotonic()
            return self.training_s < args.seconds

    clock = Clock()
    agent.learn(total_timesteps=zoo["n_timesteps"], callback=clock)
    score, std = ppo_evaluate(agent, normalisation, eval_env, args.episodes, learning.REPLAY_SEED)
    write({"final": score, "std": std, "seconds": clock.training_s, "steps": agent.num_timesteps,
           "threads": torch.get_num_threads()})
    curve.close()
    eval_env.close()
    return 0


def ppo_curve(args, zoo, out):
    """Run the PPO child in the PPO venv (`zoo`: the RL Zoo settings it trains with); its Curve."""
    curve_path = os.path.join(out, "ppo.%s.seed%d.jsonl" % (args.game, args.seed))
    command = [args.ppo_python, os.path.abspath(__file__), args.game, "--ppo_child", "--seconds", str(args.seconds),
               "--episodes", str(args.episodes), "--seed", str(args.seed), "--ppo_eval_every",
               str(args.ppo_eval_every), "--ppo_threads", str(args.ppo_threads), "--curve", curve_path]
    subprocess.run(command, cwd=ROOT, check=True)
    with open(curve_path) as stream:
        rows = [json.loads(line) for line in stream]
    final = rows.pop()
    return Curve("PPO (SB3, RL Zoo's settings)", "1 process stepping %d envs, torch on %d threads"
                 % (zoo["n_envs"], final["threads"]),
                 [(row["seconds"], row["steps"], row["score"]) for row in rows], final["steps"], final["seconds"],
                 final["final"], final["std"])


# ---- ES, through train.py --------------------------------------------------------------------------------

def es_curve(args, train_arguments, out):
    """Train with train.py for `args.seconds`; its Curve from the run's evaluations and a final replay."""
    log_dir = os.path.join(out, "es.%s.seed%d" % (args.game, args.seed))
    arguments = [args.game, "--eval_episodes", str(args.episodes)] + train_arguments + [
        "-s", str(args.seed), "--time_limit", str(args.seconds), "--log_dir", log_dir, "--fresh"]
    settings = training.settings.parse_settings(arguments)
    subprocess.run([sys.executable, os.path.join(ROOT, "train.py")] + arguments, cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL)
    paths = run_files.run_paths(log_dir, settings.run_name)
    history, evaluations = learning.read_rows(paths["history"]), learning.read_rows(paths["evaluations"])
    steps_by_generation = {row["generation"]: row["train_steps_total"] for row in history}
    points = [(row["elapsed_s"], steps_by_generation.get(row["generation"], history[-1]["train_steps_total"]),
               row["eval_score"]) for row in evaluations]
    final, final_std = learning.replay_mean(args.game, paths["current"], args.episodes)
    return Curve("ES (train.py, %s)" % settings.optimizer, "%d worker ranks and a master"
                 % settings.num_worker, points, history[-1]["train_steps_total"], history[-1]["elapsed_s"],
                 final, final_std)


# ---- the comparison --------------------------------------------------------------------------------------

def compare(curves, thresholds):
    """The printed comparison: each system's totals, the first time at each threshold, and when ES reached
    PPO's last evaluation."""
    print("%-30s %-48s %12s %9s %22s" % ("system", "cores", "train steps", "seconds", "final (fresh episodes)"))
    for curve in curves:
        print("%-30s %-48s %12d %9.0f %14.1f (std %.1f)" % (curve.name, curve.cores, curve.train_steps,
                                                            curve.seconds, curve.final, curve.final_std))
    es, ppo = curves
    for threshold in thresholds:
        es_s, ppo_s = es.first_reaching(threshold), ppo.first_reaching(threshold)
        ratio = "%.2f" % (es_s / ppo_s) if es_s is not None and ppo_s else "-"
        print("first evaluation >= %g: ES %s, PPO %s, ES / PPO %s" % (
            threshold, "%.0f s" % es_s if es_s is not None else "not reached",
            "%.0f s" % ppo_s if ppo_s is not None else "not reached", ratio))
    if ppo.points:
        seconds, _, score = ppo.points[-1]
        es_s = es.first_reaching(score)
        print("PPO's last evaluation, %.1f at %.0f s: ES reached it at %s" % (
            score, seconds, "%.0f s" % es_s if es_s is not None else "no point of its run"))


def plot(curves, game_name, png_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(7, 4.2))
    for curve in curves:
        line, = axes.plot([point[0] for point in curve.points], [point[2] for point in curve.points], marker="o",
                          markersize=2.5, linewidth=1.5, label="%s: %s" % (curve.name, curve.cores))
        axes.plot([curve.seconds], [curve.final], marker="*", markersize=11, color=line.get_color(),
                  linestyle="none")
    axes.set_xlabel("wall-clock seconds of training")
    axes.set_ylabel("episode return (deterministic)")
    axes.set_title("%s on this machine (star: final policy on fresh episodes)" % game_name, fontsize=9)
    learning.finish_figure(figure, axes, png_path, legend_size=7)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("game", help="a game whose gym id RL_ZOO_PPO has: %s" % ", ".join(RL_ZOO_PPO))
    parser.add_argument("--seconds", type=float, required=True, help="wall-clock budget of each system")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=20, help="episodes per evaluation and final replay")
    parser.add_argument("--thresholds", type=float, nargs="*", default=[2000.0])
    parser.add_argument("--ppo_python", default=DEFAULT_PPO_PYTHON, help="python of the venv with SB3")
    parser.add_argument("--ppo_eval_every", type=float, help="PPO's seconds between evaluations (--seconds / 20)")
    parser.add_argument("--ppo_threads", type=int, default=os.cpu_count(), help="torch's threads for PPO")
    parser.add_argument("--out", default=os.path.join(ROOT, "log", "vs_ppo"), help="where the runs' logs go")
    parser.add_argument("--png", help="score against seconds (default: OUT/GAME.vs_ppo.png)")
    parser.add_argument("--ppo_child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--curve", help=argparse.SUPPRESS)
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    args = parser.parse_args(argv[:split])
    args.ppo_eval_every = args.ppo_eval_every or args.seconds / 20
    args.eval_seed = learning.REPLAY_SEED + 1  # the evaluations on the way: fresh episodes, not the final replay's
    if args.ppo_child:
        return run_ppo(args)
    try:
        env_id = config.get_game(args.game).env_id
    except config.UnknownGameError as error:
        print("error: %s" % error, file=sys.stderr)
        return 2
    if env_id not in RL_ZOO_PPO:
        print("error: no RL Zoo settings here for %s (%s); games: those on %s" % (args.game, env_id,
              ", ".join(RL_ZOO_PPO)), file=sys.stderr)
        return 2
    if not os.access(args.ppo_python, os.X_OK):
        print("error: no PPO venv at %s: python3 -m venv .venv-ppo && .venv-ppo/bin/pip install -r "
              "bench/requirements-ppo.txt (or give --ppo_python)" % args.ppo_python, file=sys.stderr)
        return 2
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    print("%s (%s), %.0f s each, seed %d, %d cores on this machine" % (args.game, env_id, args.seconds, args.seed,
                                                                       os.cpu_count()), flush=True)
    curves = [es_curve(args, argv[split + 1:], out)]
    print("ES done: %d evaluations" % len(curves[0].points), flush=True)
    curves.append(ppo_curve(args, RL_ZOO_PPO[env_id], out))
    compare(curves, args.thresholds)
    png_path = args.png or os.path.join(out, "%s.vs_ppo.png" % args.game)
    os.makedirs(os.path.dirname(os.path.abspath(png_path)), exist_ok=True)
    plot(curves, args.game, png_path)
    print("score against seconds: %s" % png_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
