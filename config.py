"""Registry of named games: the environment each one plays and the network that plays it.

A game of estool's name keeps estool's network (sizes, output activation, noise, time input),
so that parameter files published for estool load here and play the same.

    get_game("bullet_racecar")    # a registered game
    get_game("Pendulum-v1")       # any gymnasium id: the network is sized from the env's spaces

`python config.py` prints the table.
"""

from __future__ import annotations

import contextlib
import ctypes
import difflib
import importlib
import math
import os
import sys
import types
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace

import cli

ACTIVATIONS = ("tanh", "relu", "sigmoid", "passthru", "softmax")
# A noisy layer's noise std is exp(NOISE_LOG_STD_FACTOR * log_std + noise_bias), as in estool.
NOISE_LOG_STD_FACTOR = 0.5
# The noise std a random start (--init_gain) gives a noisy layer: estool's zero log-std means a std of 1 on actions
# bounded by 1, so the first policies act at random (training episodes of about 10 steps on the hopper).
RANDOM_START_NOISE_STD = 0.05
# How the network's output becomes env.step's action (see Game.action_mode).
ACTION_MODES = ("raw", "scale", "argmax")
# The time input of estool's networks that have one: t/TIME_FACTOR, t the step in the episode.
TIME_FACTOR = 1000
# Hidden layers of a network made for a gymnasium id given directly (estool's size for small tasks).
DEFAULT_HIDDEN_LAYERS = (32, 16)


class UnknownGameError(ValueError):
    """A game name that is neither registered here nor a gymnasium id; the message is one line."""


class UnsupportedEnvError(UnknownGameError):
    """A gymnasium id whose observation or action space a feed-forward policy cannot play."""


@dataclass(frozen=True)
class Game:
    """One trainable task: an environment and the policy network that plays it.

    layers are the hidden sizes, first to last; a 0 is no layer (estool's (10, 0) is one hidden
    layer of 10) and () is a linear policy.
    output_noise[i] says whether layer i (hidden 1, hidden 2, output) has an evolved log-std per
    unit; as in estool it is indexed by layer, so a one-hidden-layer net (layers[1] == 0) uses
    entries 0 and 1 and ignores entry 2. Missing entries are False.
    alive_bonus: the per-step reward the env pays for not having fallen (pybullet's walkers),
    which --remove_alive_bonus subtracts from training rewards; 0 where there is none.
    action_mode: 'raw' passes the output vector to env.step as it is (estool's games);
    'scale' maps tanh outputs in [-1, 1] onto [action_low, action_high]; 'argmax' picks the index
    of the largest output, plus action_low[0] (a Discrete space's start).
    """

    name: str
    env_id: str
    input_size: int
    output_size: int
    layers: tuple[int, ...]
    activation: str
    noise_bias: float = 0.0
    output_noise: tuple[bool, ...] = (False, False, False)
    time_factor: int = 0
    max_steps: int | None = None
    env_kwargs: tuple[tuple[str, object], ...] = ()
    description: str = ""
    action_mode: str = "raw"
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    alive_bonus: float = 0.0

    def __post_init__(self):
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"{self.name}: activation {self.activation!r} is not one of {ACTIVATIONS}")
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"{self.name}: action_mode {self.action_mode!r} is not one of {ACTION_MODES}")
        if any(not isinstance(size, int) or size < 0 for size in self.layers):
            raise ValueError(f"{self.name}: hidden layer sizes must be whole numbers >= 0, got {self.layers}")
        if self.input_size < 1 or self.output_size < 1:
            raise ValueError(f"{self.name}: input and output sizes must be positive")
        if self.action_mode == "scale" and not (
            len(self.action_low) == len(self.action_high) == self.output_size
        ):
            raise ValueError(f"{self.name}: action_mode 'scale' needs one low and high per output")

    @property
    def layer_shapes(self) -> tuple[tuple[int, int], ...]:
        """(inputs, outputs) of each layer; the time input, if any, is one more input to the first."""
        first_inputs = self.input_size + (1 if self.time_factor > 0 else 0)
        sizes = [first_inputs, *self.hidden_sizes, self.output_size]
        return tuple(zip(sizes[:-1], sizes[1:]))

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return tuple(size for size in self.layers if size > 0)

    def layer_is_noisy(self, index: int) -> bool:
        return index < len(self.output_noise) and bool(self.output_noise[index])

    @property
    def layer_param_counts(self) -> tuple[int, ...]:
        """How many numbers each layer takes in the flat parameter vector: its weights, biases, then noise log-stds."""
        return tuple(
            inputs * outputs + outputs + (outputs if self.layer_is_noisy(index) else 0)
            for index, (inputs, outputs) in enumerate(self.layer_shapes)
        )

    @property
    def param_count(self) -> int:
        """Length of the flat parameter vector."""
        return sum(self.layer_param_counts)

    def starting_params(self, gain: float, rng, readout_gain: float | None = None):
        """The numpy vector where a run's search starts. A network with hidden layers starts as a random network:
        every layer's weights drawn from N(0, gain^2 / its inputs) by rng (a numpy Generator), layer by layer from
        the first, the output layer's scaled by readout_gain / gain instead (None: the same gain); the biases at 0,
        and a noisy layer's noise at a std of RANDOM_START_NOISE_STD. With the output layer drawn, the first policy
        acts at random and a change of a hidden weight moves the actions at once (bench/hidden_stall.py); at
        readout_gain 0 the network starts as a linear policy does, acting nothing, its hidden layers a random
        expansion of the inputs that the output layer's first steps make visible. A linear policy has no hidden
        layer and starts at 0 for any gain. gain 0: the zero vector, estool's."""
        import numpy as np  # as game_from_env_id does: listing the games (python config.py) needs no numpy

        params = np.zeros(self.param_count)
        if gain and len(self.layer_shapes) > 1:
            layer_starts = np.cumsum((0,) + self.layer_param_counts)
            start_log_std = (math.log(RANDOM_START_NOISE_STD) - self.noise_bias) / NOISE_LOG_STD_FACTOR
            last = len(self.layer_shapes) - 1
            for index, ((inputs, outputs), start) in enumerate(zip(self.layer_shapes, layer_starts)):
                weights = rng.standard_normal(inputs * outputs)  # drawn whatever the readout's gain: one stream
                layer_gain = readout_gain if index == last and readout_gain is not None else gain
                params[start:start + inputs * outputs] = weights * (layer_gain / math.sqrt(inputs))
                if self.layer_is_noisy(index):
                    noise_start = start + inputs * outputs + outputs
                    params[noise_start:noise_start + outputs] = start_log_std
        return params

    def sigma_scale(self, hidden_share: float):
        """A multiplier of the starting sigma per parameter: `hidden_share` for the hidden layers' numbers, 1 for
        the output layer's (its weights, biases and noise log-stds). A linear policy's is all ones."""
        import numpy as np

        hidden_count = sum(self.layer_param_counts[:-1])
        return np.concatenate([np.full(hidden_count, float(hidden_share)), np.ones(self.layer_param_counts[-1])])

    @property
    def env_kwargs_dict(self) -> dict[str, object]:
        return dict(self.env_kwargs)

    def summary(self) -> str:
        """One line describing the network, for logs."""
        hidden = "-".join(str(size) for size in self.hidden_sizes) or "linear"
        noise = "".join("T" if flag else "F" for flag in self.output_noise)
        time_part = f" time/{self.time_factor}" if self.time_factor > 0 else ""
        return (
            f"{self.name}: {self.env_id} {self.input_size}{time_part} -> {hidden} -> "
            f"{self.output_size} {self.activation}, noise {noise} bias {self.noise_bias}, "
            f"{self.param_count} params"
        )


def _estool_games() -> tuple[Game, ...]:
    """estool's games that have an environment here (docs/estool_games.md lists them).

    Left out, for want of the env: bullet_cartpole (no CartPoleContinuousBulletEnv in
    pybullet_envs_gymnasium), bullet_ant_custom (NoDeathAnt), slimevolley, rocketlander, carracing
    (estool's 64-number latent input), osimrun and the roboschool games. bullet_reacher is
    estool's robo_reacher network on the pybullet reacher, whose spaces are the same (9 in, 2 out).
    Observation and action sizes of every env here match estool's table.
    """
    fft, ttt = (False, False, True), (True, True, True)  # which layers evolve their noise (estool's names)
    return (
        Game("cartpole_swingup", "CartPoleSwingUp-v0", 5, 1, (10, 0), "tanh", max_steps=1000,
             description="swing a pole up from hanging and balance it on a cart (custom env)"),
        Game("bullet_pendulum", "InvertedPendulumSwingupBulletEnv-v0", 5, 1, (25, 5), "passthru",
             output_noise=fft, time_factor=1000,
             description="pybullet inverted pendulum swing-up on a cart"),
        Game("bullet_double_pendulum", "InvertedDoublePendulumBulletEnv-v0", 9, 1, (45, 5),
             "passthru", output_noise=fft,
             description="pybullet inverted double pendulum balanced on a cart"),
        Game("bullet_reacher", "ReacherBulletEnv-v0", 9, 2, (45, 10), "passthru",
             output_noise=fft, time_factor=1000,
             description="pybullet two-joint arm reaching a target (estool's robo_reacher network)"),
        Game("bullet_ant", "AntBulletEnv-v0", 28, 8, (64, 32), "tanh", output_noise=fft,
             time_factor=1000, alive_bonus=1.0, description="pybullet four-legged ant walking forward"),
        Game("bullet_ant_deterministic", "AntBulletEnv-v0", 28, 8, (32, 16), "tanh",
             time_factor=1000, alive_bonus=1.0, description="pybullet ant with a smaller net and no output noise"),
        Game("bullet_ant_tiny", "AntBulletEnv-v0", 28, 8, (16, 0), "tanh", output_noise=fft,
             time_factor=1000, alive_bonus=1.0, description="pybullet ant with one 16-unit hidden layer"),
        Game("bullet_half_cheetah", "HalfCheetahBulletEnv-v0", 26, 6, (64, 32), "tanh",
             alive_bonus=1.0, description="pybullet half cheetah running forward"),
        Game("bullet_walker", "Walker2DBulletEnv-v0", 22, 6, (110, 30), "passthru",
             output_noise=fft, time_factor=1000, alive_bonus=1.0, description="pybullet 2D biped walker"),
        Game("bullet_hopper", "HopperBulletEnv-v0", 15, 3, (75, 15), "passthru",
             output_noise=fft, time_factor=1000, alive_bonus=1.0, description="pybullet one-legged hopper"),
        Game("bullet_humanoid", "HumanoidBulletEnv-v0", 44, 17, (220, 85), "passthru",
             output_noise=fft, time_factor=1000, alive_bonus=2.0, description="pybullet 3D humanoid walking"),
        Game("bullet_racecar", "RacecarBulletEnv-v0", 2, 2, (20, 20), "passthru",
             time_factor=1000, max_steps=1000,
             description="pybullet racecar driving to a ball (custom env)"),
        Game("bullet_minitaur", "MinitaurBulletEnv-v0", 28, 8, (64, 32), "tanh",
             max_steps=1000, description="pybullet minitaur quadruped running (custom env)"),
        Game("bullet_minitaur_stoc", "MinitaurBulletEnv-v0", 28, 8, (64, 32), "tanh",
             output_noise=ttt, max_steps=1000,
             description="minitaur with evolved noise on every layer (custom env)"),
        Game("bullet_minitaur_duck", "MinitaurDuckBulletEnv-v0", 28, 8, (64, 32), "tanh",
             max_steps=1000, description="minitaur carrying a duck on its back (custom env)"),
        Game("bullet_minitaur_duck_stoc", "MinitaurDuckBulletEnv-v0", 28, 8, (64, 32), "tanh",
             noise_bias=-1.0, output_noise=ttt, max_steps=1000,
             description="minitaur with duck, evolved noise on every layer (custom env)"),
        Game("bullet_minitaur_ball", "MinitaurBallBulletEnv-v0", 28, 8, (64, 32), "tanh",
             max_steps=1000, description="minitaur carrying a ball on its back (custom env)"),
        Game("bullet_minitaur_ball_stoc", "MinitaurBallBulletEnv-v0", 28, 8, (64, 32), "tanh",
             noise_bias=-1.0, output_noise=ttt, max_steps=1000,
             description="minitaur with ball, evolved noise on every layer (custom env)"),
        Game("bullet_kuka_grasping", "KukaBulletEnv-v0", 9, 3, (64, 32), "tanh", max_steps=1000,
             description="pybullet kuka arm grasping an object from a tray (custom env)"),
        Game("bullet_kuka_grasping_stoc", "KukaBulletEnv-v0", 9, 3, (64, 32), "tanh",
             output_noise=fft, max_steps=1000,
             description="kuka grasping with evolved output noise (custom env)"),
        Game("biped", "BipedalWalker-v3", 24, 4, (40, 40), "tanh",
             description="Box2D bipedal walker on easy terrain"),
        Game("bipedhard", "BipedalWalkerHardcore-v3", 24, 4, (40, 40), "tanh",
             description="Box2D bipedal walker with stumps, pits and stairs"),
        Game("bipedhard_stoc", "BipedalWalkerHardcore-v3", 24, 4, (120, 20), "passthru",
             output_noise=ttt, time_factor=1000,
             description="hardcore walker, bigger net with evolved noise on every layer"),
    )


# How a recipe starts a network given with --hidden (or --hidden game): a random start (--init_gain 0.5) whose step is
# matched to the length of the features its output layer reads (--match_linear_step). Neither changes a linear
# policy's run.
_NETWORK_START = types.MappingProxyType({"init_gain": 0.5, "match_linear_step": True})
# How a recipe's pepg searches a policy with hidden layers (a recipe's "network_settings", which a linear policy does
# not take): its hidden layers at a tenth of the output layer's sigma (--hidden_sigma 0.1). The ant's estool network
# walks so (1518.5 at 5 M steps, seed 0; docs/results.md).
_NETWORK_SEARCH = types.MappingProxyType({"hidden_sigma": 0.1})
# The hopper's networks also pair their seeds: the two sides of a mirrored pair play the same episodes
# (--paired_seeds) and the mean follows each pair's own difference (--rank_fitness 0), since on a network's first
# plateau the parameters change the fitness by less than the episode does. Measured (docs/results.md): a layer of 64
# 2009.3 and 1977.6 at 1.5 M steps (without the two: 2079.5, and 309.9 on seed 1, which stalled), estool's 75-15
# network 2255.8 and 2174.2 at 5 M (without them: 2278.7 and 2252.6, and 2,000 about 1 M steps later). The linear
# policy is worse with them (1869.3 and 2122.3, against 2169.6 and 2176.2), and the ant's estool network was flat at
# 980-989 with them from 1.89 M to 3.81 M steps (without them: 1,003 at 3.04 M, 1518.5 at 5 M), so neither takes them.
_HOPPER_NETWORK_SEARCH = types.MappingProxyType(dict(_NETWORK_SEARCH, paired_seeds=True, rank_fitness=False))

# The ant: standing still (the alive bonus) is its local optimum, so the bonus becomes a penalty for a fall,
# training episodes stop at 300 steps and the progress term counts 3 times, back to 1 over generations 25-62 of
# population 128 (`-n 2 -t 64`, where it was measured): at population 32 that is generations 100-248, the same
# candidates, and `-n 2 -t 16` reaches 2037.3 and 2041.9 at 5 M steps (counted in its own generations, 1566.4).
_ANT_RECIPE = types.MappingProxyType({
    "optimizer": "pepg", "hidden": "0", "obs_norm": True, "remove_alive_bonus": 1.0, "fall_penalty": 200.0,
    "train_max_steps": 300, "progress_weight": 3.0, "progress_weight_final": 1.0, "progress_anneal_start": 25,
    "progress_anneal_end": 62, "progress_anneal_population": 128, **_NETWORK_START,
    "optimizer_settings": types.MappingProxyType({
        "update_rule": "clipup", "learning_rate": 0.03, "sigma_init": 0.04, "sigma_decay": 1.0,
        "weight_decay": 0.0}),
    "network_settings": _NETWORK_SEARCH,
})

# Training defaults that measured best for a game (bench/learning.py; the README's results table).
# train.py takes each value unless the command line gives that flag; the optimizer_settings apply
# only when the run's optimizer is the recipe's, and the network_settings only then and for a policy
# with hidden layers.
TRAINING_RECIPES: Mapping[str, Mapping[str, object]] = types.MappingProxyType({
    "bullet_hopper": types.MappingProxyType({
        "optimizer": "pepg", "hidden": "0", "obs_norm": True, "remove_alive_bonus": 1.0, **_NETWORK_START,
        "optimizer_settings": types.MappingProxyType({
            "update_rule": "clipup", "learning_rate": 0.0075, "sigma_init": 0.04, "sigma_decay": 1.0,
            "weight_decay": 0.0}),
        "network_settings": _HOPPER_NETWORK_SEARCH,
    }),
    "AntBulletEnv-v0": _ANT_RECIPE,
    # The named ant trains the same linear policy without estool's t/1000 input: its training episodes stop at 300
    # steps, so the time would reach 0.3 in training and 1 in the evaluations. Files name the network they hold,
    # so model.py replays these and estool's (64, 32) ones alike.
    # Its sigma is 0.03 (the gym id's 0.04 gave 1935.0 and 1955.9 here, 0.03 gave 1973.3 and 1968.9).
    "bullet_ant": types.MappingProxyType(dict(_ANT_RECIPE, time_input=False, optimizer_settings=types.MappingProxyType(
        dict(_ANT_RECIPE["optimizer_settings"], sigma_init=0.03)))),
    # The racecar keeps the design card's CMA-ES and estool's 20-20 network, started at random (--init_gain 0.5;
    # from estool's zero start the evaluation at generation 9 is -100.8, about random driving's -110), and scores
    # each candidate on 4 episodes (-e 4): a ball 5-7 m away at a random bearing moves one episode's score by more
    # than a candidate's parameters do. 50 generations, seeds 0 and 1: best evaluations -19.29 and -20.06 (the
    # latter by generation 19); on one episode the random start's best was -22.6, the zero start's -28.7
    # (docs/results.md).
    "bullet_racecar": types.MappingProxyType({
        "optimizer": "cma",
        "optimizer_settings": types.MappingProxyType({"init_gain": 0.5, "num_episode": 4}),
    }),
    # BipedalWalker pays -100 for a fall: in training that cost is cancelled (a negative fall penalty), so
    # trying a stride is not worse than standing still; the evaluations keep it.
    "biped": types.MappingProxyType({
        "optimizer": "pepg", "hidden": "0", "obs_norm": True, "fall_penalty": -100.0,
        "optimizer_settings": types.MappingProxyType({
            "update_rule": "clipup", "learning_rate": 0.03, "sigma_init": 0.2, "sigma_decay": 1.0,
            "weight_decay": 0.0}),
    }),
})


def _build_registry() -> types.MappingProxyType:
    games = _estool_games()
    by_name = {game.name: game for game in games}
    if len(by_name) != len(games):
        raise RuntimeError("config.py registers a game name twice")
    return types.MappingProxyType(by_name)


GAMES: Mapping[str, Game] = _build_registry()


@contextlib.contextmanager
def silenced_stdout(descriptors: tuple[int, ...] = (1,)) -> Iterator[None]:
    """Send file descriptor 1 (or the ones given) to /dev/null, so C-level prints such as
    pybullet's argv[0]= on stdout and its build-time banner on stderr don't reach the terminal."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {descriptor: os.dup(descriptor) for descriptor in descriptors}
    devnull_fd = os.open(os.devnull, os.O_WRONLY)
    try:
        for descriptor in descriptors:
            os.dup2(devnull_fd, descriptor)
        yield
    finally:
        # C stdio may still hold buffered text meant for the silenced descriptors.
        with contextlib.suppress(Exception):
            ctypes.CDLL(None).fflush(None)
        sys.stdout.flush()
        sys.stderr.flush()
        for descriptor, saved_fd in saved.items():
            os.dup2(saved_fd, descriptor)
            os.close(saved_fd)
        os.close(devnull_fd)


def register_all_envs() -> None:
    """Make every env id a game can name known to gymnasium: ours and pybullet_envs_gymnasium's."""
    import pybullet_envs_gymnasium  # noqa: F401  (registers its ids on import)

    from custom_envs import register_envs

    register_envs()


def gymnasium_ids() -> list[str]:
    import gymnasium

    register_all_envs()
    return sorted(gymnasium.registry)


def get_game(name: str) -> Game:
    """The game of that name, or a network sized for a gymnasium id given directly."""
    game = GAMES.get(name)
    if game is not None:
        return game
    import gymnasium

    register_all_envs()
    if ":" in name:  # gymnasium's "package.module:EnvId-v0": the module registers the id when imported
        module_name, env_name = name.split(":", 1)
        try:
            importlib.import_module(module_name)
        except Exception as error:  # not importable, or it failed as it loaded
            raise UnknownGameError(f"cannot import {cli.quoted(module_name)} for {cli.quoted(name)} "
                                   f"({type(error).__name__}: {cli.shortened(str(error), cli.QUOTE_LIMIT)}): check "
                                   f"the module is on PYTHONPATH and imports cleanly") from None
        if env_name in gymnasium.registry:
            return replace(game_from_env_id(env_name), name=name)
    if name in gymnasium.registry:
        return game_from_env_id(name)
    raise UnknownGameError(unknown_game_message(name))


def unknown_game_message(name: str) -> str:
    """One line: what was wrong, the closest names, and where the list is."""
    candidates = list(GAMES) + gymnasium_ids()
    by_lower = {candidate.lower(): candidate for candidate in candidates}
    close = difflib.get_close_matches(name.lower(), list(by_lower), n=5, cutoff=0.6)
    hint = f"did you mean {', '.join(by_lower[match] for match in close)}? " if close else ""
    return (
        f"unknown game {cli.quoted(name)}: {hint}give a game name (`python config.py` lists them) "
        f"or a registered gymnasium id such as Pendulum-v1"
    )


def game_from_env_id(env_id: str) -> Game:
    """Size a network from the env's spaces: Box actions get tanh outputs scaled to the bounds
    (identity if a bound is infinite), Discrete actions the argmax of the outputs."""
    import gymnasium
    import numpy as np
    from gymnasium import spaces

    try:
        with silenced_stdout():
            env = gymnasium.make(env_id, disable_env_checker=True)
    except Exception as error:  # e.g. a MuJoCo env whose package is not installed
        first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise UnsupportedEnvError(f"{env_id} cannot be created here ({first_line}); pick another env") from None
    try:
        observation_space, action_space = env.observation_space, env.action_space
    finally:
        with silenced_stdout():
            env.close()
    if not isinstance(observation_space, spaces.Box):
        raise UnsupportedEnvError(
            f"{env_id} has a {type(observation_space).__name__} observation space: "
            f"only Box observations can feed a feed-forward policy; pick another env"
        )
    input_size = int(np.prod(observation_space.shape))
    known_bonus = [game.alive_bonus for game in GAMES.values() if game.env_id == env_id]
    common = dict(name=env_id, env_id=env_id, input_size=input_size,
                  layers=DEFAULT_HIDDEN_LAYERS, alive_bonus=known_bonus[0] if known_bonus else 0.0)
    if isinstance(action_space, spaces.Discrete):
        return Game(**common, output_size=int(action_space.n), activation="passthru",
                    action_mode="argmax", action_low=(int(action_space.start),),
                    description=f"{env_id} (network sized from its spaces, argmax action)")
    if isinstance(action_space, spaces.Box) and len(action_space.shape) == 1:
        low = tuple(float(value) for value in action_space.low)
        high = tuple(float(value) for value in action_space.high)
        output_size = int(action_space.shape[0])
        if all(math.isfinite(value) for value in low + high):
            return Game(**common, output_size=output_size, activation="tanh",
                        action_mode="scale", action_low=low, action_high=high,
                        description=f"{env_id} (network sized from its spaces, tanh scaled to bounds)")
        return Game(**common, output_size=output_size, activation="passthru",
                    description=f"{env_id} (network sized from its spaces, unbounded actions)")
    raise UnsupportedEnvError(
        f"{env_id} has a {type(action_space).__name__} action space of shape {action_space.shape}: "
        f"only Discrete and 1-D Box actions are supported; pick another env"
    )


def with_network(game: Game, hidden: tuple[int, ...] | None = None, activation: str | None = None,
                 time_factor: int | None = None) -> Game:
    """The game played by another network: these hidden sizes (() is linear), activation and/or
    time input (t/time_factor as one more input; 0: none). None keeps the game's.

    A network given hidden sizes this way has no evolved output noise: its policy is deterministic.
    """
    changes = {"activation": activation or game.activation}
    if hidden is not None:
        changes.update(layers=tuple(hidden), output_noise=(), noise_bias=0.0)
    if time_factor is not None:
        changes.update(time_factor=time_factor)
    changed = replace(game, **changes)
    return game if network_of(changed) == network_of(game) else changed


def network_of(game: Game) -> dict:
    """What decides a game's network and parameter layout: written to every file a run leaves."""
    return {"hidden": list(game.hidden_sizes), "activation": game.activation,
            "output_noise": [game.layer_is_noisy(index) for index in range(len(game.layer_shapes))],
            "noise_bias": game.noise_bias, "time_factor": game.time_factor}


def game_with_network(game: Game, network) -> Game:
    """The game played by the network a file describes (network_of's dict); ValueError if it is not one."""
    if not isinstance(network, dict):
        raise ValueError("its \"network\" is not an object")
    hidden, activation = network.get("hidden"), network.get("activation")
    noise, noise_bias = network.get("output_noise", []), network.get("noise_bias", 0.0)
    if not (isinstance(hidden, list) and all(isinstance(size, int) and not isinstance(size, bool) and 0 < size
                                             < 1_000_000 for size in hidden)):
        raise ValueError("its network's \"hidden\" is not a list of layer sizes")
    if activation not in ACTIVATIONS:
        raise ValueError(f"its network's activation {cli.quoted(activation)} is not one of {', '.join(ACTIVATIONS)}")
    if not (isinstance(noise, list) and all(isinstance(flag, bool) for flag in noise)):
        raise ValueError("its network's \"output_noise\" is not a list of true/false")
    if not (isinstance(noise_bias, (int, float)) and not isinstance(noise_bias, bool) and math.isfinite(noise_bias)):
        raise ValueError("its network's \"noise_bias\" is not a number")
    time_factor = network.get("time_factor", game.time_factor)
    if not (isinstance(time_factor, int) and not isinstance(time_factor, bool) and 0 <= time_factor < 1_000_000_000):
        raise ValueError("its network's \"time_factor\" is not a whole number >= 0 (0: no time input)")
    played = replace(game, layers=tuple(hidden), activation=activation, output_noise=tuple(noise),
                     noise_bias=float(noise_bias), time_factor=time_factor)
    return game if network_of(played) == network_of(game) else played


def markdown_table() -> str:
    """The named games as the README's table: environment, network and parameter count."""
    lines = ["| game | environment | inputs | hidden | outputs | activation | output noise | time input | parameters |",
             "|---|---|---|---|---|---|---|---|---|"]
    for game in GAMES.values():
        hidden = ", ".join(str(size) for size in game.layers if size)
        noise = "".join("T" if flag else "F" for flag in game.output_noise)
        time_input = f"t/{game.time_factor}" if game.time_factor else "-"
        lines.append(f"| `{game.name}` | {game.env_id} | {game.input_size} | {hidden} | {game.output_size} | "
                     f"{game.activation} | {noise} | {time_input} | {game.param_count} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv == ["--markdown"]:
        print(markdown_table())
        return 0
    if argv:
        print("usage: python config.py [--markdown]   (lists the named games; --markdown as the README's table)",
              file=sys.stderr)
        return 2
    try:
        for game in GAMES.values():
            print(f"{game.name:28s} {game.param_count:6d}  {game.env_id:36s} {game.description}")
        sys.stdout.flush()
    except BrokenPipeError:  # `python config.py | head`: the reader has all it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


if __name__ == "__main__":
    sys.exit(main())
