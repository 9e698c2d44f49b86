"""Cart-pole swing-up: the pole starts hanging down and must be swung up and balanced.

The task estool's `cartpole_swingup` scores refer to (its published CMA-ES model,
zoo/cartpole_swingup.cma.json, scores 919 here on average over 100 episodes): a 0.5 kg cart
on a track, a 0.6 m pole of 0.5 kg, gravity 9.82 m/s^2, cart friction 0.1, force = 10 N x
action (action clipped to [-1, 1]), explicit Euler steps of 0.01 s.

- theta is the pole's angle from upright (positive tilts the tip towards -x).
- observation (5,): [x, x_dot, cos(theta), sin(theta), theta_dot].
- reward per step: (cos(theta) + 1) / 2 x cos(x / 2.4 x pi / 2), in [0, 1] while on the track.
- terminated when |x| > 2.4 m; truncated after 1000 steps (the env counts them itself).
- start state: normal around [x, x_dot, theta, theta_dot] = [0, 0, pi, 0], std 0.2 each.

Pure Python scalar maths: a step costs a few microseconds.
"""

from __future__ import annotations

import math

import gymnasium
import numpy as np
from gymnasium import spaces

GRAVITY_M_S2 = 9.82
CART_MASS_KG = 0.5
POLE_MASS_KG = 0.5
POLE_LENGTH_M = 0.6
FORCE_PER_ACTION_N = 10.0
CART_FRICTION = 0.1
TIME_STEP_S = 0.01
MAX_STEPS = 1000
TRACK_HALF_LENGTH_M = 2.4
START_MEAN = (0.0, 0.0, math.pi, 0.0)
START_STD = 0.2

_TOTAL_MASS_KG = CART_MASS_KG + POLE_MASS_KG
_POLE_MASS_LENGTH = POLE_MASS_KG * POLE_LENGTH_M


class CartPoleSwingUpEnv(gymnasium.Env):
    """Swing the pole up and keep it upright near the track's centre; see the module docstring."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": round(1.0 / TIME_STEP_S)}

    def __init__(self, render_mode: str | None = None, render_width: int = 600, render_height: int = 400):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.render_width = render_width
        self.render_height = render_height
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        unbounded = np.finfo(np.float32).max
        observation_high = np.array([unbounded, unbounded, 1.0, 1.0, unbounded])
        self.observation_space = spaces.Box(-observation_high, observation_high, dtype=np.float64)
        self._state = (0.0, 0.0, math.pi, 0.0)  # x, x_dot, theta, theta_dot
        self._steps_taken = 0
        self._figure = None  # matplotlib window of render_mode='human'
        self._image = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start = self.np_random.normal(loc=START_MEAN, scale=START_STD)
        self._state = tuple(float(value) for value in start)
        self._steps_taken = 0
        if self.render_mode == "human":
            self.render()
        return self._observation(), {}

    def step(self, action):
        force_n = FORCE_PER_ACTION_N * min(max(float(action[0]), -1.0), 1.0)
        x, x_dot, theta, theta_dot = self._state
        sin_theta = math.sin(theta)
        cos_theta = math.cos(theta)
        friction_force_n = CART_FRICTION * x_dot
        x_acceleration = (
            -2.0 * _POLE_MASS_LENGTH * theta_dot * theta_dot * sin_theta
            + 3.0 * POLE_MASS_KG * GRAVITY_M_S2 * sin_theta * cos_theta
            + 4.0 * (force_n - friction_force_n)
        ) / (4.0 * _TOTAL_MASS_KG - 3.0 * POLE_MASS_KG * cos_theta * cos_theta)
        theta_acceleration = (
            -3.0 * _POLE_MASS_LENGTH * theta_dot * theta_dot * sin_theta * cos_theta
            + 6.0 * _TOTAL_MASS_KG * GRAVITY_M_S2 * sin_theta
            + 6.0 * (force_n - friction_force_n) * cos_theta
        ) / (4.0 * POLE_LENGTH_M * _TOTAL_MASS_KG - 3.0 * _POLE_MASS_LENGTH * cos_theta * cos_theta)
        # Positions advance with the old velocities, then velocities with the accelerations.
        x += x_dot * TIME_STEP_S
        theta += theta_dot * TIME_STEP_S
        x_dot += x_acceleration * TIME_STEP_S
        theta_dot += theta_acceleration * TIME_STEP_S
        self._state = (x, x_dot, theta, theta_dot)
        self._steps_taken += 1

        reward = 0.5 * (math.cos(theta) + 1.0) * math.cos(x / TRACK_HALF_LENGTH_M * (0.5 * math.pi))
        terminated = abs(x) > TRACK_HALF_LENGTH_M
        truncated = self._steps_taken >= MAX_STEPS
        if self.render_mode == "human":
            self.render()
        return self._observation(), reward, terminated, truncated, {}

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human'"
            )
            return None
        frame = self._draw_frame()
        if self.render_mode == "rgb_array":
            return frame
        self._show(frame)
        return None

    def close(self):
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = self._image = None

    def _observation(self) -> np.ndarray:
        x, x_dot, theta, theta_dot = self._state
        return np.array((x, x_dot, math.cos(theta), math.sin(theta), theta_dot))

    def _draw_frame(self) -> np.ndarray:
        """White background, black track, red cart, blue pole, drawn with numpy masks."""
        width, height = self.render_width, self.render_height
        pixels_per_m = width / 5.0  # the view spans x in [-2.5, 2.5] m
        frame = np.full((height, width, 3), 255, dtype=np.uint8)
        rows = np.arange(height)[:, None]
        cols = np.arange(width)[None, :]
        x, _, theta, _ = self._state
        cart_col = width / 2.0 + x * pixels_per_m
        cart_row = height / 2.0
        cart_half_width_px, cart_half_height_px = 0.2 * pixels_per_m, 0.1 * pixels_per_m

        track_half_px = TRACK_HALF_LENGTH_M * pixels_per_m
        track_row = cart_row + cart_half_height_px + 2
        track = (np.abs(rows - track_row) <= 1) & (np.abs(cols - width / 2.0) <= track_half_px)
        frame[track] = (0, 0, 0)
        cart = (np.abs(rows - cart_row) <= cart_half_height_px) & (
            np.abs(cols - cart_col) <= cart_half_width_px
        )
        frame[cart] = (220, 40, 40)

        # Pole: pixels within half its width of the segment pivot-tip (image rows grow down).
        pole_length_px = POLE_LENGTH_M * pixels_per_m
        tip_col = cart_col - pole_length_px * math.sin(theta)
        tip_row = cart_row - pole_length_px * math.cos(theta)
        seg_col, seg_row = tip_col - cart_col, tip_row - cart_row
        along = ((cols - cart_col) * seg_col + (rows - cart_row) * seg_row) / pole_length_px**2
        along = np.clip(along, 0.0, 1.0)
        distance_sq = (cols - cart_col - along * seg_col) ** 2 + (rows - cart_row - along * seg_row) ** 2
        pole_half_width_px = max(1.5, 0.025 * pixels_per_m)
        frame[distance_sq <= pole_half_width_px**2] = (40, 80, 220)
        return frame

    def _show(self, frame: np.ndarray) -> None:
        """Show the frame in a matplotlib window (needs an interactive backend and a display)."""
        import matplotlib.pyplot as plt

        if self._figure is None:
            self._figure, axes = plt.subplots()
            axes.set_axis_off()
            self._image = axes.imshow(frame)
            plt.show(block=False)
        else:
            self._image.set_data(frame)
        plt.pause(1.0 / self.metadata["render_fps"])
