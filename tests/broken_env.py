"""A gymnasium env that raises after a few steps, to test how the trainer reports a failing environment.

`python train.py tests.broken_env:BrokenAfterSteps-v0` imports this module, which registers the id.
"""

import gymnasium
import numpy as np


class BrokenAfterSteps(gymnasium.Env):
    observation_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.steps = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.steps += 1
        if self.steps > 3:
            raise RuntimeError("simulated physics failure")
        return np.zeros(2, np.float32), 0.0, False, False, {}


gymnasium.register(id="BrokenAfterSteps-v0", entry_point=BrokenAfterSteps, max_episode_steps=100)


class NaNRewardSometimes(gymnasium.Env):
    """Returns a NaN reward in about half of its episodes (decided by the episode's seed)."""

    observation_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.steps = 0
        self.poisoned = self.np_random.random() < 0.5
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.steps += 1
        reward = float("nan") if self.poisoned and self.steps == 2 else float(action[0])
        return np.zeros(2, np.float32), reward, self.steps >= 5, False, {}


gymnasium.register(id="NaNRewardSometimes-v0", entry_point=NaNRewardSometimes)
