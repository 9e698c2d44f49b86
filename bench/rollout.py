"""Rollout overhead: what make_env's wrappers and the policy add on top of the raw env.step.

    python bench/rollout.py [--game bullet_ant] [--episodes 6] [--episode_len 500] [--repeats 3] [--obs_norm]

Times each episode a few times (the best counts) and alternates, so machine load hits all alike:
  simulate   model.simulate() on make_env's env (policy + wrappers + NaN checks),
  replay     the raw unwrapped env stepped with the very actions simulate() took (same physics),
  random     the raw unwrapped env stepped with uniform random actions, same episode lengths.
With --obs_norm, simulate works as a training worker with normalisation does: the policy reads
normalised observations (mean 0, std 1, so the actions and the physics stay the same) and every
observation is gathered into the statistics; `plain` is simulate without either, alternated with
it, so their ratio is what normalisation costs.
The overhead is simulate vs replay; random actions change the physics' cost, so that ratio is
shown too. Target: policy + wrappers cost at most 10% on top of raw env.step.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import gymnasium
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import config  # noqa: E402
import model  # noqa: E402


class ActionRecorder(gymnasium.Wrapper):
    """Keeps a copy of every action passed to step."""

    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def step(self, action):
        self.actions.append(np.array(action, copy=True))
        return self.env.step(action)


def time_raw_episode(raw_env, env_seed: int, actions) -> float:
    start_s = time.perf_counter()
    raw_env.reset(seed=env_seed)
    for action in actions:
        raw_env.step(action)
    return time.perf_counter() - start_s


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="bullet_ant")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--episode_len", type=int, default=500, help="max steps per episode")
    parser.add_argument("--repeats", type=int, default=3, help="timings per episode; the best counts")
    parser.add_argument("--obs_norm", action="store_true", help="normalise observations and gather their statistics")
    args = parser.parse_args(argv)

    game = config.get_game(args.game)
    policy = model.make_model(game)
    rng = np.random.default_rng(0)
    policy.set_model_params(policy.random_params(rng, stdev=0.1))
    gather = None
    plain_policy = model.make_model(game)
    plain_policy.set_model_params(policy.params)
    if args.obs_norm:
        gather = model.ObservationStats(game.input_size)
        policy.set_observation_normalization(model.ObservationNormalization(
            np.zeros(game.input_size), np.ones(game.input_size)))
    env = model.make_env(game)
    recorder = ActionRecorder(model.make_env(game))
    with config.silenced_stdout():
        raw_env = gymnasium.make(game.env_id, disable_env_checker=True).unwrapped
        raw_env.reset(seed=0)
    action_low, action_high = raw_env.action_space.low, raw_env.action_space.high

    totals_s = {"simulate": 0.0, "replay": 0.0, "random": 0.0}
    if args.obs_norm:
        totals_s["plain"] = 0.0
    total_steps = 0
    for seed in range(args.episodes):
        recorder.actions.clear()
        model.simulate(policy, recorder, num_episode=1, seed=seed, max_len=args.episode_len)
        policy_actions = list(recorder.actions)
        random_actions = rng.uniform(action_low, action_high, size=(len(policy_actions), len(action_low)))
        env_seed = model.episode_seed(seed, 0)
        # Alternate the order so a burst of load on the shared machine doesn't favour one side.
        order = ["simulate", "replay", "random"] + (["plain"] if args.obs_norm else [])
        if seed % 2:
            order.reverse()
        best_s = {kind: float("inf") for kind in order}
        for _ in range(args.repeats):
            for kind in order:
                if kind in ("simulate", "plain"):
                    start_s = time.perf_counter()
                    _, steps = model.simulate(policy if kind == "simulate" else plain_policy, env, num_episode=1,
                                              seed=seed, max_len=args.episode_len,
                                              observation_stats=gather if kind == "simulate" else None)
                    elapsed_s = time.perf_counter() - start_s
                    assert steps[0] == len(policy_actions), "simulate is not reproducible"
                else:
                    actions = policy_actions if kind == "replay" else random_actions
                    elapsed_s = time_raw_episode(raw_env, env_seed, actions)
                best_s[kind] = min(best_s[kind], elapsed_s)
        for kind, elapsed_s in best_s.items():
            totals_s[kind] += elapsed_s
        total_steps += len(policy_actions)

    per_step_us = {kind: total_s / total_steps * 1e6 for kind, total_s in totals_s.items()}
    print(f"{game.name} ({game.param_count} params), {total_steps} steps in {args.episodes} episodes"
          + (", observations normalised and gathered" if args.obs_norm else ""))
    for kind, value_us in per_step_us.items():
        print(f"  {kind:8s} {value_us:8.1f} us/step  ({totals_s[kind]:.3f} s)")
    obs = raw_env.observation_space.sample()
    calls = 5000
    start_s = time.perf_counter()
    for t in range(calls):
        policy.get_action(obs, t, rng)
    print(f"  get_action alone {(time.perf_counter() - start_s) / calls * 1e6:.1f} us/call")
    replay_ratio = per_step_us["simulate"] / per_step_us["replay"]
    random_ratio = per_step_us["simulate"] / per_step_us["random"]
    print(f"ratio simulate / raw env.step (same actions): {replay_ratio:.3f} "
          f"(overhead {(replay_ratio - 1) * 100:+.1f}%, target <= +10%)")
    print(f"ratio simulate / raw env.step (random actions): {random_ratio:.3f}")
    if args.obs_norm:
        print(f"ratio normalised / plain simulate: {per_step_us['simulate'] / per_step_us['plain']:.3f}")
    with config.silenced_stdout():
        env.close()
        recorder.close()
        raw_env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
