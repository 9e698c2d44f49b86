"""Gymnasium envs that fail in the ways a trainer must survive: raising, hanging, NaN rewards.

`python train.py tests.broken_env:BrokenAfterSteps-v0` imports this module, which registers the ids.
"""

import os
import time

import gymnasium
import numpy as np


HANG_DIR_VARIABLE = "TRAIN_TEST_HANG_DIR"


class StepCountingEnv(gymnasium.Env):
    """Two zero observations, one action, and a count of the steps since reset."""

    observation_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.steps = 0
        return np.zeros(2, np.float32), {}


class BrokenAfterSteps(StepCountingEnv):
    def step(self, action):
        self.steps += 1
        if self.steps > 3:
            raise RuntimeError("simulated physics failure")
        return np.zeros(2, np.float32), 0.0, False, False, {}


class HangsInStep(StepCountingEnv):
    """Never returns from its fourth step, like a simulator stuck in C code. With HANG_DIR_VARIABLE set, it first
    leaves a file named by its pid in that directory, so a test knows when a worker is stuck."""

    def step(self, action):
        self.steps += 1
        if self.steps > 3 and os.environ.get(HANG_DIR_VARIABLE):
            open(os.path.join(os.environ[HANG_DIR_VARIABLE], str(os.getpid())), "w").close()
        while self.steps > 3:
            time.sleep(1.0)
        return np.zeros(2, np.float32), 0.0, False, False, {}


class FailsInTheSecondGeneration(StepCountingEnv):
    """Raises on its sixth reset: one when the env is made, then with one worker and -t 4 the
    first job of generation 1."""

    def reset(self, *, seed=None, options=None):
        self.resets = getattr(self, "resets", 0) + 1
        if self.resets == 6:
            raise RuntimeError("simulated failure in the second generation")
        return super().reset(seed=seed, options=options)

    def step(self, action):
        self.steps += 1
        return np.zeros(2, np.float32), float(action[0]), self.steps >= 3, False, {}


class NaNRewardSometimes(StepCountingEnv):
    """Returns a NaN reward in about half of its episodes (decided by the episode's seed)."""

    def reset(self, *, seed=None, options=None):
        observation, info = super().reset(seed=seed, options=options)
        self.poisoned = self.np_random.random() < 0.5
        return observation, info

    def step(self, action):
        self.steps += 1
        reward = float("nan") if self.poisoned and self.steps == 2 else float(action[0])
        return np.zeros(2, np.float32), reward, self.steps >= 5, False, {}


class SlowSteps(StepCountingEnv):
    """A slow simulator that keeps stepping: each step sleeps SLOW_STEP_S (no CPU), and an episode lasts
    from 2 to 24 steps as its seed says, so one worker may wait for another for several seconds."""

    SLOW_STEP_S = 0.25

    def reset(self, *, seed=None, options=None):
        observation, info = super().reset(seed=seed, options=options)
        self.length = int(self.np_random.integers(2, 25))
        return observation, info

    def step(self, action):
        self.steps += 1
        time.sleep(self.SLOW_STEP_S)
        return np.zeros(2, np.float32), float(action[0]), self.steps >= self.length, False, {}


class LongEpisodes(StepCountingEnv):
    """A slow simulator with long episodes, as bullet_minitaur's: each step sleeps STEP_S (no CPU) and an episode
    lasts `episode_steps` steps (20 s or more by default, 3 s as MediumEpisodes-v0), unless --train_max_steps caps
    it."""

    STEP_S = 0.005

    def __init__(self, episode_steps=4000):
        self.episode_steps = episode_steps

    def step(self, action):
        self.steps += 1
        time.sleep(self.STEP_S)
        return np.zeros(2, np.float32), float(action[0]), self.steps >= self.episode_steps, False, {}


gymnasium.register(id="BrokenAfterSteps-v0", entry_point=BrokenAfterSteps, max_episode_steps=100)
gymnasium.register(id="HangsInStep-v0", entry_point=HangsInStep, max_episode_steps=100)
gymnasium.register(id="FailsInTheSecondGeneration-v0", entry_point=FailsInTheSecondGeneration)
gymnasium.register(id="NaNRewardSometimes-v0", entry_point=NaNRewardSometimes)
gymnasium.register(id="SlowSteps-v0", entry_point=SlowSteps)
gymnasium.register(id="LongEpisodes-v0", entry_point=LongEpisodes)
gymnasium.register(id="MediumEpisodes-v0", entry_point=LongEpisodes, kwargs={"episode_steps": 600})
