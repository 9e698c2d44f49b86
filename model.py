"""The policy network, episode rollouts, parameter files, and the replay/record CLI.

    python model.py bullet_racecar log/bullet_racecar.cma.1.32.best.json --episodes 100
    python model.py cartpole_swingup best.json --record swingup.gif

The network and its flat parameter layout are estool's, so estool's published models load and
score the same: per layer, the (inputs, outputs) weight matrix row-major, the bias, then (where the
game enables output noise for that layer) a log-std per unit. Noise of std
exp(0.5 * log_std + noise_bias) is added before the layer's activation in stochastic mode only.
Hidden layers use tanh (relu for 'relu' games); the output layer uses the game's activation. estool
indexed a 3-list of activations by layer, so its one-hidden-layer nets used the hidden activation
on the output; every such estool game is 'tanh', where the two agree.

A file of ours names its network ("network": train.py's --hidden/--activation) and the
observation normalization its parameters were evaluated with; load_param_file rebuilds both,
and files without them (estool's, older ones) replay on the game's network with raw observations.
"""

from __future__ import annotations

import cli

if __name__ == "__main__":  # a stop signal during the imports below: one line, no traceback
    cli.stop_quietly_while_starting()

import dataclasses
import errno
import math
import os
import re
import sys
import time
import types
from collections.abc import Callable

import gymnasium
import numpy as np

import config
import run_files
from config import NOISE_LOG_STD_FACTOR, Game, UnknownGameError, get_game, silenced_stdout

DEFAULT_RECORD_FPS = 30
RECORD_EXTENSIONS = (".gif", ".mp4")


class ParamFileError(ValueError):
    """A parameter file that cannot be used for the game; the message is one line."""


class NonFiniteError(RuntimeError):
    """The environment returned a NaN or infinite observation or reward."""


class UsageError(ValueError):
    """A bad command-line value; the message is one line."""


class NonFiniteActionError(RuntimeError):
    """The policy's outputs are NaN or infinite (parameters so large that the network overflows)."""


def _identity(x: np.ndarray) -> np.ndarray:
    return x


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _softmax(x: np.ndarray) -> np.ndarray:
    exp = np.exp(x - np.max(x, axis=-1, keepdims=True))
    return exp / np.sum(exp, axis=-1, keepdims=True)


# 'relu' games use relu on hidden layers and the identity on the output, as in estool.
OUTPUT_ACTIVATIONS = types.MappingProxyType({
    "tanh": np.tanh,
    "relu": _identity,
    "passthru": _identity,
    "sigmoid": _sigmoid,
    "softmax": _softmax,
})


@dataclasses.dataclass(frozen=True, eq=False)
class ObservationNormalization:
    """What the policy sees of an observation: (obs - mean) / std, per value.

    The one place an observation is transformed before the policy; train.py fixes it for a
    generation from the statistics of every training episode before, and files keep it beside
    the parameters it was used with.
    """
    mean: np.ndarray
    std: np.ndarray

    def apply(self, observation: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        result = np.subtract(observation, self.mean, out=out)
        return np.divide(result, self.std, out=result)

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_json(cls, value, input_size: int, source: str) -> ObservationNormalization:
        """From a file's "observation_normalization" block; ParamFileError if it is not one."""
        try:
            mean = np.array(value["mean"], dtype=np.float64)
            std = np.array(value["std"], dtype=np.float64)
        except (TypeError, KeyError, ValueError, OverflowError):
            raise ParamFileError(f"{source}: observation_normalization must hold \"mean\" and \"std\" "
                                 f"lists of numbers") from None
        if mean.shape != (input_size,) or std.shape != (input_size,):
            raise ParamFileError(f"{source}: observation_normalization needs flat lists of {input_size} means and "
                                 f"{input_size} stds, has shapes {list(mean.shape)} and {list(std.shape)}")
        if not (np.isfinite(mean).all() and np.isfinite(std).all() and (std > 0).all()):
            raise ParamFileError(f"{source}: observation_normalization holds NaN, infinite or non-positive stds")
        return cls(mean, std)


class ObservationStats:
    """Count, sum and sum of squares of observations, per value: merged by adding, in a fixed order.

    Workers gather one per training job; the master adds them up by candidate index, so the
    statistics (and with them the whole run) are the same whatever the layout.
    """

    MIN_VARIANCE = 1e-2  # a value that barely varies is scaled up at most tenfold

    def __init__(self, size: int):
        self.count = 0
        self.total = np.zeros(size)
        self.total_squares = np.zeros(size)

    def add_episode(self, observations: np.ndarray) -> None:
        self.count += observations.shape[0]
        self.total += observations.sum(axis=0)
        self.total_squares += np.einsum("ij,ij->j", observations, observations)

    def add(self, other: ObservationStats) -> None:
        self.count += other.count
        self.total += other.total
        self.total_squares += other.total_squares

    def state(self) -> dict:
        return {"count": self.count, "total": self.total.copy(), "total_squares": self.total_squares.copy()}

    def set_state(self, state: dict) -> None:
        """Take a state() of statistics of this size; ValueError if it is not one."""
        count, total, squares = (state.get(key) for key in ("count", "total", "total_squares")) \
            if isinstance(state, dict) else (None, None, None)
        if not (isinstance(count, int) and not isinstance(count, bool) and count >= 0 and all(
                isinstance(array, np.ndarray) and array.shape == self.total.shape and array.dtype.kind == "f"
                for array in (total, squares))):
            raise ValueError("its observation statistics are not %d counts and sums" % self.total.size)
        self.count, self.total, self.total_squares = count, total.astype(np.float64), squares.astype(np.float64)

    def normalization(self) -> ObservationNormalization | None:
        """The normalization these statistics call for; None before any observation."""
        if self.count == 0:
            return None
        mean = self.total / self.count
        variance = np.maximum(self.total_squares / self.count - mean * mean, self.MIN_VARIANCE)
        return ObservationNormalization(mean, np.sqrt(variance))


class Model:
    """A feed-forward policy for one game; set its parameters, then ask it for actions."""

    def __init__(self, game: Game):
        self.game = game
        self.layer_shapes = game.layer_shapes
        self.param_count = game.param_count
        self.time_factor = float(game.time_factor)
        self.has_time_input = game.time_factor > 0
        hidden = _relu if game.activation == "relu" else np.tanh
        last = len(self.layer_shapes) - 1
        self.activations = [
            OUTPUT_ACTIVATIONS[game.activation] if index == last else hidden
            for index in range(len(self.layer_shapes))
        ]
        # Layer i's noise flag is output_noise[i], estool's indexing (see config.Game).
        self.noisy_layers = [game.layer_is_noisy(index) for index in range(len(self.layer_shapes))]
        self.is_stochastic = any(self.noisy_layers) or game.activation == "softmax"
        # Input row reused every step: observation, then the time input.
        self._input = np.zeros(self.layer_shapes[0][0])
        self._action_low = np.asarray(game.action_low, dtype=np.float64)
        self._action_span = np.asarray(game.action_high, dtype=np.float64) - self._action_low
        self.observation_normalization = None
        # True: get_action raises NonFiniteActionError instead of handing NaN or infinity to the env.
        self.refuse_non_finite_outputs = False
        self.set_model_params(np.zeros(self.param_count))

    def set_observation_normalization(self, normalization: ObservationNormalization | None) -> None:
        """Feed the policy (obs - mean) / std from now on; None feeds the raw observation."""
        if normalization is not None and normalization.mean.size != self.game.input_size:
            raise ValueError(f"{self.game.name} has {self.game.input_size} observation values, "
                             f"the normalization {normalization.mean.size}")
        self.observation_normalization = normalization

    def set_model_params(self, params: np.ndarray) -> None:
        """Load a flat parameter vector in estool's layout."""
        flat = np.array(params, dtype=np.float64).ravel()
        if flat.size != self.param_count:
            raise ValueError(
                f"{self.game.name}'s network needs {self.param_count} parameters, got {flat.size}"
            )
        if not np.isfinite(flat).all():
            raise ValueError(f"parameters for {self.game.name} contain NaN or infinite values")
        self.params = flat
        # Per layer: (weights, bias, noise std or None, activation); views into self.params.
        self.layers = []
        pointer = 0
        for (inputs, outputs), noisy, activation in zip(
            self.layer_shapes, self.noisy_layers, self.activations
        ):
            weights = flat[pointer:pointer + inputs * outputs].reshape(inputs, outputs)
            pointer += inputs * outputs
            bias = flat[pointer:pointer + outputs]
            pointer += outputs
            noise_std = None
            if noisy:
                log_std = flat[pointer:pointer + outputs]
                pointer += outputs
                noise_std = np.exp(NOISE_LOG_STD_FACTOR * log_std + self.game.noise_bias)
            self.layers.append((weights, bias, noise_std, activation))

    def random_params(self, rng: np.random.Generator, stdev: float = 0.1) -> np.ndarray:
        """A Gaussian parameter vector of the right length (for tests and starting points)."""
        return rng.standard_normal(self.param_count) * stdev

    def forward(self, obs_batch: np.ndarray, t, rng: np.random.Generator | None = None,
                deterministic: bool = False) -> np.ndarray:
        """Outputs after the output activation for a batch of observations, shape (B, out).

        t is the step index, a scalar or one per row; it is used only if the game has a time input.
        """
        return self._through(self.layers, self._input_rows(obs_batch, t), rng, deterministic)

    def last_hidden_features(self, obs_batch: np.ndarray, t=0) -> np.ndarray:
        """What the output layer reads, without noise, for a batch of observations at step t, shape (B, width): the
        last hidden layer's activations, or for a linear policy the input rows themselves (normalised, with the
        time)."""
        return self._through(self.layers[:-1], self._input_rows(obs_batch, t), None, True)

    def _input_rows(self, obs_batch, t):
        obs_batch = np.asarray(obs_batch, dtype=np.float64)
        rows = obs_batch.reshape(obs_batch.shape[0], -1)
        if self.observation_normalization is not None and rows.shape[1] == self.game.input_size:
            rows = self.observation_normalization.apply(rows)
        if self.has_time_input:
            time_column = np.broadcast_to(np.asarray(t, dtype=np.float64) / self.time_factor,
                                          (rows.shape[0],))
            rows = np.concatenate([rows, time_column[:, None]], axis=1)
        self._check_input_width(rows.shape[1])
        return rows

    def _through(self, layers, h, rng, deterministic):
        for weights, bias, noise_std, activation in layers:
            h = h @ weights + bias
            if noise_std is not None and not deterministic:
                h = h + self._require_rng(rng).standard_normal(h.shape) * noise_std
            h = activation(h)
        return h

    def get_action(self, obs: np.ndarray, t: int, rng: np.random.Generator | None = None,
                   deterministic: bool = False):
        """The action for env.step at step t; deterministic=True drops noise and sampling."""
        row = self._input
        observation = row[:-1] if self.has_time_input else row
        try:
            observation[:] = np.ravel(obs)
        except ValueError:
            self._check_input_width(np.size(obs) + (1 if self.has_time_input else 0))
            raise
        if self.observation_normalization is not None:
            self.observation_normalization.apply(observation, out=observation)
        if self.has_time_input:
            row[-1] = t / self.time_factor
        h = row
        for weights, bias, noise_std, activation in self.layers:
            h = h @ weights + bias
            if noise_std is not None and not deterministic:
                h += self._require_rng(rng).standard_normal(h.shape[0]) * noise_std
            h = activation(h)
        if self.refuse_non_finite_outputs and not np.isfinite(h).all():
            raise NonFiniteActionError(f"the policy's actions are not finite at step {t}")
        return self._to_action(h, rng, deterministic)

    def _to_action(self, outputs: np.ndarray, rng, deterministic: bool):
        if self.game.activation == "softmax":
            if deterministic:
                index = int(np.argmax(outputs))
            else:
                # Sample a category from the probabilities, as estool's sample() did.
                cumulative = np.cumsum(outputs)
                index = int(np.searchsorted(cumulative, self._require_rng(rng).random() * cumulative[-1],
                                            side="right"))
                index = min(index, outputs.shape[0] - 1)
            return index + (int(self.game.action_low[0]) if self.game.action_mode == "argmax" else 0)
        mode = self.game.action_mode
        if mode == "raw":
            return outputs
        if mode == "scale":
            return self._action_low + (outputs + 1.0) * 0.5 * self._action_span
        return int(self.game.action_low[0]) + int(np.argmax(outputs))

    def _require_rng(self, rng):
        if rng is None:
            raise ValueError(
                f"{self.game.name}'s policy is stochastic: pass rng (a numpy Generator) or deterministic=True"
            )
        return rng

    def _check_input_width(self, width: int) -> None:
        if width != self.layer_shapes[0][0]:
            raise ValueError(
                f"{self.game.name} expects {self.game.input_size} observation values, got "
                f"{width - (1 if self.has_time_input else 0)}"
            )


def make_model(game: Game) -> Model:
    return Model(game)


def make_env(game: Game, render_mode: str | None = None):
    """The game's env with only a TimeLimit wrapper (and, for the Box2D walker and pybullet's walkers, the
    wrapper that makes each episode depend on its seed only), reset once so every later episode starts alike.

    pybullet envs load their scene on the first reset and restore it on later ones, and the two
    give slightly different episodes; the warm-up reset here makes every episode a 'later' one.
    """
    config.register_all_envs()
    # OrderEnforcing and PassiveEnvChecker cost time on every step and catch nothing simulate() does.
    spec = dataclasses.replace(gymnasium.spec(game.env_id), order_enforce=False)
    kwargs = game.env_kwargs_dict
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    with silenced_stdout(descriptors=(1, 2)):  # pybullet's argv[0]= and build-time banner
        env = gymnasium.make(spec, max_episode_steps=game.max_steps, disable_env_checker=True, **kwargs)
        if type(env.unwrapped).__name__ == "BipedalWalker":
            env = FreshBox2DWorld(env)
        elif SettledBulletContacts.applies_to(env):
            env = SettledBulletContacts(env)
        env.reset(seed=0)
    return env


class FreshBox2DWorld(gymnasium.Wrapper):
    """BipedalWalker keeps one Box2D world across resets, and the world's history changes later
    episodes of the same seed; a new world per reset makes an episode depend on its seed only."""

    def __init__(self, env):
        import Box2D

        super().__init__(env)
        self._new_world = Box2D.b2World

    def reset(self, **kwargs):
        walker = self.env.unwrapped
        walker._destroy()
        walker.world = self._new_world()
        return self.env.reset(**kwargs)


class SettledBulletContacts(gymnasium.Wrapper):
    """pybullet's walkers restore a saved state on reset, but the contacts their last episode ended with
    stay in the physics' cache and change the next episode from its second step on (by 1e-8 at first,
    then chaotically): the same candidate scored -7.26 in a fresh env and -6.92 after another's episode
    (bullet_hopper, tests/test_learning.py). Which episode ran before on a worker depends on the layout
    and the batching, so the history did too. Each reset here first resets and takes one step without
    torque, which leaves the cache as the start pose makes it, and then resets as asked: an episode
    depends on its seed only. That costs a reset and a step more an episode (0.6 ms on the hopper, 0.9 on
    the ant). The racecar and minitaur, which are not MJCF envs, showed no such dependence."""

    @staticmethod
    def applies_to(env) -> bool:
        from pybullet_envs_gymnasium.env_bases import MJCFBaseBulletEnv  # imported by config.register_all_envs

        return isinstance(env.unwrapped, MJCFBaseBulletEnv)

    def __init__(self, env):
        super().__init__(env)
        self._no_torque = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)

    def reset(self, **kwargs):
        self.env.reset(seed=0)
        self.env.step(self._no_torque)
        return self.env.reset(**kwargs)


def episode_seed(seed: int, episode: int) -> int:
    """The env seed of episode `episode` of a job whose seed is `seed`."""
    if seed < 0 or episode < 0:
        raise ValueError(f"seeds and episode indices must be >= 0, got seed {seed}, episode {episode}")
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def policy_noise_rng(seed: int, episode: int) -> np.random.Generator:
    """The Generator for the policy's noise in that episode: a child of the env seed's sequence,
    so it never replays the env's own random stream."""
    return np.random.default_rng(np.random.SeedSequence([seed, episode]).spawn(1)[0])


def simulate(model: Model, env, num_episode: int = 1, seed: int = 0, train_mode: bool = True,
             max_len: int = -1, step_callback: Callable[[], None] | None = None,
             reward_offset: float = 0.0, observation_stats: ObservationStats | None = None,
             fall_penalty: float = 0.0, progress_weight: float = 1.0) -> tuple[list[float], list[int]]:
    """Run episodes; return each one's total reward and step count.

    Episode i resets with seed episode_seed(seed, i) and draws policy noise from
    policy_noise_rng(seed, i). train_mode=True samples the policy's noise (estool's training);
    False plays the mean action. max_len > 0 caps an episode's steps. step_callback, if given,
    is called after every reset and step (to render or record).
    reward_offset is subtracted from every step's reward (training without the alive bonus);
    fall_penalty is subtracted once from an episode the env terminates (a walker's fall, not a
    truncation or the max_len cap); progress_weight reweighs the progress term of a pybullet
    walker's reward (its env's `rewards[1]`); observation_stats, if given, gathers every
    observation the policy was shown.
    """
    rewards, steps = [], []
    walker = env.unwrapped if progress_weight != 1.0 else None
    for episode in range(num_episode):
        env_seed = episode_seed(seed, episode)
        rng = policy_noise_rng(seed, episode)
        obs, _ = env.reset(seed=env_seed)
        _check_finite(obs, 0.0, env, episode, env_seed, 0)
        if step_callback is not None:
            step_callback()
        seen = _ObservationBuffer(model.game.input_size) if observation_stats is not None else None
        total_reward = 0.0
        t = 0
        while True:
            if seen is not None:
                seen.append(obs)
            action = model.get_action(obs, t, rng, deterministic=not train_mode)
            obs, reward, terminated, truncated, _ = env.step(action)
            t += 1
            reward = float(reward)
            if not (math.isfinite(reward) and np.isfinite(obs).all()):
                _check_finite(obs, reward, env, episode, env_seed, t)
            total_reward += reward - reward_offset
            if walker is not None:
                total_reward += (progress_weight - 1.0) * float(walker.rewards[1])
            if terminated and fall_penalty:
                total_reward -= fall_penalty
            if step_callback is not None:
                step_callback()
            if terminated or truncated or t == max_len:
                break
        if seen is not None:
            observation_stats.add_episode(seen.rows())
        rewards.append(total_reward)
        steps.append(t)
    return rewards, steps


class _ObservationBuffer:
    """An episode's observations as rows of one array that doubles when full."""

    def __init__(self, size: int):
        self._rows = np.empty((256, size))
        self._count = 0

    def append(self, observation) -> None:
        if self._count == self._rows.shape[0]:
            self._rows = np.concatenate([self._rows, np.empty_like(self._rows)])
        self._rows[self._count] = np.ravel(observation)
        self._count += 1

    def rows(self) -> np.ndarray:
        return self._rows[:self._count]


def _check_finite(obs, reward: float, env, episode: int, env_seed: int, step: int) -> None:
    bad = []
    if not np.isfinite(obs).all():
        bad.append("observation")
    if not math.isfinite(reward):
        bad.append(f"reward ({reward})")
    if bad:
        env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        raise NonFiniteError(
            f"{env_id} returned a non-finite {' and '.join(bad)} at step {step} of episode "
            f"{episode} (env seed {env_seed})"
        )


@dataclasses.dataclass
class ParamFile:
    """A parameter file's contents: the parameters, the network they are for (the game's own unless
    the file names another), the observation normalization they were evaluated with, the rest."""
    params: np.ndarray
    game: Game
    observation_normalization: ObservationNormalization | None
    info: dict

    def policy(self) -> Model:
        policy = make_model(self.game)
        policy.set_model_params(self.params)
        policy.set_observation_normalization(self.observation_normalization)
        return policy


def load_params(path: str, game: Game) -> tuple[np.ndarray, dict]:
    """Parameters from our JSON files ({"params": [...], ...}) or estool's ([params, score] or
    [params...]); info holds the file's other fields (estool's score as "score")."""
    loaded = load_param_file(path, game)
    return loaded.params, loaded.info


def load_param_file(path: str, game: Game) -> ParamFile:
    """A parameter file of ours or estool's, checked against `game` (or the network the file names)."""
    try:
        content = cli.read_json_file(path, "a parameter .json file written by train.py or estool")
    except cli.InputFileError as error:
        raise ParamFileError(str(error)) from None

    shape_hint = 'expected {"params": [...]}, estool\'s [params, score] or a list of numbers'
    if isinstance(content, dict):
        if "params" not in content:
            raise ParamFileError(f"{path} has no \"params\" key: {shape_hint}")
        raw, info = content["params"], {k: v for k, v in content.items() if k != "params"}
        info["format"] = "ours"
    elif isinstance(content, list) and len(content) == 2 and isinstance(content[0], list):
        raw, info = content[0], {"score": content[1], "format": "estool"}
    elif isinstance(content, list):
        raw, info = content, {"format": "plain list"}
    else:
        raise ParamFileError(f"{path} holds a JSON {type(content).__name__}: {shape_hint}")

    if not isinstance(raw, list) or not all(
        isinstance(value, (int, float)) and not isinstance(value, bool) for value in raw
    ):
        raise ParamFileError(f"{path}: the parameters are not a flat list of numbers; {shape_hint}")
    try:
        params = np.array(raw, dtype=np.float64)
    except OverflowError:
        raise ParamFileError(f"{path} holds an integer too large for a float parameter") from None
    if "network" in info:
        try:
            game = config.game_with_network(game, info["network"])
        except ValueError as error:
            raise ParamFileError(f"{path}: {error}") from None
    if params.size != game.param_count:
        raise ParamFileError(
            f"{path} has {params.size} parameters but {game.name}'s network needs "
            f"{game.param_count}: was it trained for another game?"
        )
    if not np.isfinite(params).all():
        raise ParamFileError(f"{path} contains NaN or infinite parameters; it cannot be replayed")
    normalization = None
    if info.get("observation_normalization") is not None:
        normalization = ObservationNormalization.from_json(info["observation_normalization"], game.input_size, path)
    return ParamFile(params, game, normalization, info)


def trained_game_name(info: dict):
    """The game a train.py file says it was trained on (meta.game.name), or None."""
    meta = info.get("meta")
    game = meta.get("game") if isinstance(meta, dict) else None
    name = game.get("name") if isinstance(game, dict) else None
    return name if isinstance(name, str) else None


class RecordingError(OSError):
    """A video could not be written; the message is one line and says why."""


class FrameWriter:
    """Writes rgb frames to a .gif (Pillow) or .mp4 (H.264 by imageio-ffmpeg's ffmpeg) file.

    Frames go to a temporary file beside the target, renamed into place by close() only once the
    encoder has reported success and the data is synced: a failed (a full disk: ffmpeg's exit
    status, Pillow's OSError) or interrupted recording raises RecordingError or the interruption
    and leaves nothing under the target's name. GIF frames are kept palettised (one byte a pixel)
    until close() and thinned to at most GIF_MAX_FPS, since GIF delays are whole centiseconds and
    viewers slow down anything faster than 2 cs a frame.
    """

    GIF_MAX_FPS = 50
    MP4_CRF = 25  # imageio's default quality for libx264

    def __init__(self, path: str, fps: float):
        self.path = path
        self.frame_count = 0
        self._offered = 0
        self._fps = fps
        self._ffmpeg = None
        self._ffmpeg_log = None
        self._frame_shape = None
        self._gif_frames = []
        self._is_gif = path.lower().endswith(".gif")
        handle, self._temporary = run_files.temporary_beside(
            path, run_files.TEMPORARY_SUFFIX + os.path.splitext(path)[1].lower())  # ffmpeg goes by the extension
        os.close(handle)
        if self._is_gif:
            self._keep_every = max(1, math.ceil(fps / self.GIF_MAX_FPS - 1e-9))
            self._frame_ms = 1000.0 * self._keep_every / fps

    def append(self, frame) -> None:
        if frame is None:
            raise RecordingError("env.render() returned no frame in rgb_array mode")
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape[0] < 1 or frame.shape[1] < 1:
            raise RecordingError(f"a rendered frame has shape {frame.shape}, not (height, width, 3)")
        if self._frame_shape is None:
            self._frame_shape = frame.shape
        elif frame.shape != self._frame_shape:
            raise RecordingError(f"the rendered frames changed size from {self._frame_shape} to {frame.shape}")
        self._offered += 1
        if not self._is_gif:
            self._write_to_ffmpeg(frame)
        elif (self._offered - 1) % self._keep_every == 0:
            from PIL import Image

            self._gif_frames.append(Image.fromarray(frame).convert("P", palette=Image.Palette.ADAPTIVE))
        else:
            return
        self.frame_count += 1

    def _write_to_ffmpeg(self, frame: np.ndarray) -> None:
        if self._ffmpeg is None:
            try:
                self._start_ffmpeg(frame.shape[1], frame.shape[0])
            except (OSError, RuntimeError) as error:  # no ffmpeg binary, no room for its log
                raise RecordingError(f"cannot start ffmpeg: {getattr(error, 'strerror', None) or error}") from None
        try:
            self._ffmpeg.stdin.write(frame.data)
        except (BrokenPipeError, ValueError):  # ffmpeg ended early: its log says why
            self._ffmpeg.wait()
            raise RecordingError(self._ffmpeg_failure()) from None

    def _start_ffmpeg(self, width: int, height: int) -> None:
        import subprocess
        import tempfile
        from fractions import Fraction

        import imageio_ffmpeg

        command = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-nostats", "-loglevel", "error",
                   "-f", "rawvideo", "-vcodec", "rawvideo", "-s", f"{width}x{height}", "-pix_fmt", "rgb24",
                   "-r", str(Fraction(self._fps).limit_denominator()), "-i", "-", "-an",
                   "-vcodec", "libx264", "-pix_fmt", "yuv420p", "-crf", str(self.MP4_CRF)]
        if width % 2 or height % 2:  # H.264 in yuv420p needs even sizes: pad by a pixel
            command += ["-vf", f"pad={width + width % 2}:{height + height % 2}"]
        self._ffmpeg_log = tempfile.TemporaryFile()
        # Its own session: a Ctrl-C in the terminal reaches this process, which ends ffmpeg in discard().
        with cli.deferred_stop():  # an ffmpeg started but not remembered would outlive this process
            self._ffmpeg = subprocess.Popen(command + [self._temporary], stdin=subprocess.PIPE,
                                            stdout=subprocess.DEVNULL, stderr=self._ffmpeg_log,
                                            start_new_session=True)

    def _ffmpeg_failure(self) -> str:
        self._ffmpeg_log.seek(0)
        lines = [line.strip() for line in self._ffmpeg_log.read().decode("utf-8", "replace").splitlines()]
        lines = [re.sub(r"^\[[^]]*\] *", "", line) for line in lines if line]  # "[out#0/mp4 @ 0x...] why"
        disk_full = [line for line in lines if os.strerror(errno.ENOSPC) in line]
        reason = (disk_full or lines or [f"exit status {self._ffmpeg.returncode}"])[0]
        return f"ffmpeg failed: {reason}"

    def close(self) -> None:
        """Finish the file and move it into place; RecordingError (nothing under the name) if that fails."""
        try:
            if self.frame_count == 0:
                raise RecordingError("no frame was rendered, so there is no video to write")
            try:
                if self._is_gif:
                    first, *rest = self._gif_frames
                    first.save(self._temporary, format="GIF", save_all=True, append_images=rest,
                               duration=self._frame_ms, loop=0)
                else:
                    try:
                        self._ffmpeg.stdin.close()
                    except BrokenPipeError:  # ffmpeg ended before reading it all: its status says why
                        pass
                    if self._ffmpeg.wait() != 0:
                        raise RecordingError(self._ffmpeg_failure())
                with open(self._temporary, "rb") as written:
                    os.fsync(written.fileno())  # a delayed write error shows here, not after the rename
                os.replace(self._temporary, self.path)
            except RecordingError:
                raise
            except OSError as error:
                raise RecordingError(error.strerror or str(error)) from None
        finally:
            self.discard()

    def discard(self) -> None:
        """Stop the encoder and drop the temporary file (after a failure; after close() it is already gone)."""
        self._gif_frames = []
        if self._ffmpeg is not None:
            if self._ffmpeg.poll() is None:
                self._ffmpeg.kill()
                self._ffmpeg.wait()
            for stream in (self._ffmpeg.stdin, self._ffmpeg_log):
                try:
                    stream.close()
                except OSError:  # the pipe's last bytes could not go to an ended ffmpeg
                    pass
        if os.path.exists(self._temporary):
            os.unlink(self._temporary)


MAX_EPISODES = 100_000
MAX_SEED = 2**64 - 1  # train.py's episode seeds are 64-bit
MAX_STEPS = 10_000_000


def _parse_args(argv):
    parser = cli.OneLineErrorParser(
        prog="model.py",
        description="Replay a trained policy: print each episode's reward and steps, "
                    "optionally show it (--render) or record it (--record).",
    )
    parser.add_argument("game", help="a game name from config.py or a gymnasium id")
    parser.add_argument("file", help="parameter file: ours ({\"params\": ...}) or estool's")
    parser.add_argument("--episodes", type=int, default=1,
                        help=f"episodes to play, 1 to {MAX_EPISODES:,} (100 is the 'solved' test); default 1")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episodes, 0 to 2**64-1; default 0")
    parser.add_argument("--render", action="store_true", help="show the episodes in a window")
    parser.add_argument("--record", metavar="OUT", help="write a video: OUT.mp4 or OUT.gif")
    parser.add_argument("--max_steps", type=int, default=-1,
                        help=f"cap each episode's steps, 1 to {MAX_STEPS:,}; default -1, the game's own limit")
    parser.add_argument("--stochastic", action="store_true",
                        help="sample the policy's noise as in training (default: mean action)")
    return parser.parse_args(argv)


def _validate(args) -> None:
    if not 1 <= args.episodes <= MAX_EPISODES:
        raise UsageError(f"--episodes must be from 1 to {MAX_EPISODES:,}, got {cli.quoted(args.episodes)}")
    if not 0 <= args.seed <= MAX_SEED:
        raise UsageError(f"--seed must be from 0 to 2**64-1, got {cli.quoted(args.seed)}")
    if args.max_steps != -1 and not 1 <= args.max_steps <= MAX_STEPS:
        raise UsageError(f"--max_steps must be a number of steps from 1 to {MAX_STEPS:,}, got "
                         f"{cli.quoted(args.max_steps)}")
    if args.record is not None:
        extension = os.path.splitext(args.record)[1].lower()
        if extension not in RECORD_EXTENSIONS:
            raise UsageError(f"--record {cli.shown(args.record)}: give a file ending in .mp4 or .gif")
        if os.path.isdir(args.record):
            raise UsageError(f"--record {cli.shown(args.record)} is a directory: give a file path ending in .mp4 "
                             f"or .gif")
        if args.render:
            raise UsageError("--render and --record cannot be combined: pick one")
    if args.render and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UsageError("--render opens a window and needs a display (DISPLAY is not set): "
                         "use --record out.gif to watch the policy headless")


def _wall_clock_pacer(fps: float) -> Callable[[], None]:
    """Sleeps so that frames are shown no faster than fps (envs draw themselves in 'human' mode)."""
    period_s = 1.0 / fps
    next_frame_s = time.perf_counter()

    def pace():
        nonlocal next_frame_s
        next_frame_s += period_s
        delay_s = next_frame_s - time.perf_counter()
        if delay_s > 0:
            time.sleep(delay_s)
        else:
            next_frame_s = time.perf_counter()

    return pace


def main(argv=None) -> int:
    args = _parse_args(argv)
    try:
        _validate(args)
        game = get_game(args.game)
        loaded = load_param_file(args.file, game)
    except (UsageError, UnknownGameError, ParamFileError) as error:
        print(f"error: {cli.shortened(str(error))}", file=sys.stderr)  # bounded, whatever a message quoted
        return 2
    written_for = trained_game_name(loaded.info)
    if written_for not in (None, game.name):
        print(f"note: {cli.shown(args.file)} was trained on {cli.quoted(written_for)}, replayed here on "
              f"{cli.quoted(game.name)}", file=sys.stderr)

    with np.errstate(all="ignore"):  # exp() of a huge log-std: an infinite noise, caught as actions below
        model = loaded.policy()
    model.refuse_non_finite_outputs = True
    render_mode = "human" if args.render else "rgb_array" if args.record else None
    env = None
    writer = None
    try:
        env = make_env(game, render_mode=render_mode)
        fps = float(env.metadata.get("render_fps") or DEFAULT_RECORD_FPS)
        step_callback = None
        if args.record:
            try:
                with cli.deferred_stop():  # the temporary file is created and remembered as one step
                    writer = FrameWriter(args.record, fps)
            except OSError as error:
                # makedirs says "File exists" when a part of the path is a file
                reason = "a part of the path is a file" if isinstance(error, FileExistsError) else \
                    error.strerror or error
                print(f"error: cannot write {cli.shown(args.record)} ({reason}): pick another path", file=sys.stderr)
                return 2
            step_callback = lambda: writer.append(env.render())  # noqa: E731
        elif args.render:
            step_callback = _wall_clock_pacer(fps)

        try:
            # Huge but finite parameters overflow the network: refuse_non_finite_outputs says so in one
            # line, where numpy would print a warning per operation.
            with np.errstate(all="ignore"):
                rewards, steps = simulate(model, env, num_episode=args.episodes, seed=args.seed,
                                          train_mode=args.stochastic, max_len=args.max_steps,
                                          step_callback=step_callback)
            if writer is not None:
                writer.close()
        except NonFiniteActionError as error:
            print(f"error: {error} with the parameters of {cli.shown(args.file)}: they overflow the network "
                  f"(values too large?); replay a file train.py wrote", file=sys.stderr)
            return 2
        except NonFiniteError as error:
            print(f"error: {error} under the parameters of {cli.shown(args.file)}: they cannot be replayed",
                  file=sys.stderr)
            return 2
        except RecordingError as error:
            hint = "free some space or pick another path" if os.strerror(errno.ENOSPC) in str(error) else \
                "pick another path"
            print(f"error: cannot write {cli.shown(args.record)} ({error}): {hint}; no video was written",
                  file=sys.stderr)
            return 2
    finally:
        with cli.deferred_stop():  # clean-up is never cut short
            if writer is not None:
                writer.discard()
            if env is not None:
                with silenced_stdout():
                    env.close()
    mode = "stochastic" if args.stochastic else "deterministic"
    for episode, (reward, step_count) in enumerate(zip(rewards, steps)):
        print(f"episode {episode}: reward {reward:.4f} steps {step_count}")
    if args.episodes > 1:
        scores = np.array(rewards)
        print(f"{game.name} over {args.episodes} episodes ({mode}, seed {args.seed}): "
              f"mean {scores.mean():.4f} std {scores.std():.4f} "
              f"min {scores.min():.4f} max {scores.max():.4f}")
    if writer is not None:
        print(f"wrote {writer.frame_count} frames to {args.record}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run_command(main))
