"""Every registered game builds, matches estool's network, and rolls out reproducibly; plus the
network's parameter layout and semantics checked against a reference written from the spec."""

import dataclasses
import math

import gymnasium
import numpy as np
import pytest

import config
import model

# Parameter counts from estool's game table (docs/estool_games.md), an independent check of the
# layout arithmetic. bullet_reacher uses robo_reacher's net.
ESTOOL_PARAM_COUNTS = {
    "cartpole_swingup": 71,
    "bullet_pendulum": 312,
    "bullet_double_pendulum": 687,
    "bullet_minitaur_duck": 4200,
    "bullet_kuka_grasping": 2819,
    "bullet_kuka_grasping_stoc": 2822,
    "bullet_minitaur_duck_stoc": 4304,
    "bullet_minitaur_ball": 4200,
    "bullet_minitaur_ball_stoc": 4304,
    "bullet_half_cheetah": 4006,
    "bullet_humanoid": 30384,
    "bullet_ant": 4272,
    "bullet_ant_deterministic": 1624,
    "bullet_ant_tiny": 616,
    "bullet_walker": 6162,
    "bullet_hopper": 2466,
    "bullet_racecar": 542,
    "bullet_minitaur": 4200,
    "bullet_minitaur_stoc": 4304,
    "bipedhard_stoc": 5768,
    "bipedhard": 2804,
    "biped": 2804,
    "bullet_reacher": 979,
}

ROLLOUT_STEPS = 40


def test_every_registered_game_has_an_estool_count():
    assert set(config.GAMES) == set(ESTOOL_PARAM_COUNTS)


@pytest.mark.parametrize("name", sorted(config.GAMES))
def test_game_builds_and_rolls_out_reproducibly(name):
    game = config.get_game(name)
    assert game is config.GAMES[name]
    policy = model.make_model(game)
    assert policy.param_count == game.param_count == ESTOOL_PARAM_COUNTS[name]

    env = model.make_env(game)
    assert env.observation_space.shape == (game.input_size,)
    assert env.action_space.shape == (game.output_size,)
    policy.set_model_params(policy.random_params(np.random.default_rng(7), stdev=0.5))
    first = model.simulate(policy, env, num_episode=2, seed=11, max_len=ROLLOUT_STEPS)
    rewards, steps = first
    assert len(rewards) == len(steps) == 2
    assert all(math.isfinite(reward) for reward in rewards)
    assert all(1 <= step_count <= ROLLOUT_STEPS for step_count in steps)

    assert model.simulate(policy, env, num_episode=2, seed=11, max_len=ROLLOUT_STEPS) == first
    other_env = model.make_env(game)
    assert model.simulate(policy, other_env, num_episode=2, seed=11, max_len=ROLLOUT_STEPS) == first
    with config.silenced_stdout():
        env.close()
        other_env.close()


def test_make_env_adds_no_checker_or_order_wrappers():
    env = model.make_env(config.get_game("bullet_hopper"))
    chain = []
    layer = env
    while isinstance(layer, gymnasium.Wrapper):
        chain.append(type(layer).__name__)
        layer = layer.env
    assert chain == ["SettledBulletContacts", "TimeLimit"]  # the first makes an episode depend on its seed only
    assert env.spec.max_episode_steps == 1000


def test_max_steps_of_the_game_limits_episodes():
    game = config.get_game("Pendulum-v1")
    short = model.make_env(dataclasses.replace(game, max_steps=7))
    policy = model.make_model(game)
    _, steps = model.simulate(policy, short, num_episode=1, seed=0)
    assert steps == [7]


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "CartPole-v1"])
def test_gymnasium_id_given_directly(env_id):
    game = config.get_game(env_id)
    env = model.make_env(game)
    assert game.input_size == env.observation_space.shape[0]
    policy = model.make_model(game)
    policy.set_model_params(policy.random_params(np.random.default_rng(3), stdev=1.0))
    obs, _ = env.reset(seed=1)
    for t in range(30):
        action = policy.get_action(obs, t, np.random.default_rng(t))
        assert env.action_space.contains(np.asarray(action, dtype=env.action_space.dtype))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    first = model.simulate(policy, env, num_episode=3, seed=5, max_len=60)
    assert model.simulate(policy, model.make_env(game), num_episode=3, seed=5, max_len=60) == first
    assert all(math.isfinite(reward) for reward in first[0])


def test_gymnasium_id_network_shapes():
    pendulum = config.get_game("Pendulum-v1")
    assert (pendulum.input_size, pendulum.output_size) == (3, 1)
    assert pendulum.action_mode == "scale" and pendulum.activation == "tanh"
    assert pendulum.action_low == (-2.0,) and pendulum.action_high == (2.0,)
    cartpole = config.get_game("CartPole-v1")
    assert (cartpole.input_size, cartpole.output_size) == (4, 2)
    assert cartpole.action_mode == "argmax"
    assert cartpole.layers == config.DEFAULT_HIDDEN_LAYERS


def test_unknown_game_message_is_one_line_with_close_names():
    with pytest.raises(config.UnknownGameError) as caught:
        config.get_game("bullet_racer")
    message = str(caught.value)
    assert "\n" not in message
    assert "bullet_racecar" in message
    with pytest.raises(config.UnknownGameError) as caught:
        config.get_game("pendulum-v1")
    assert "Pendulum-v1" in str(caught.value)


def test_games_registry_is_read_only():
    with pytest.raises(TypeError):
        config.GAMES["new"] = config.GAMES["biped"]


# --- network semantics, against a reference forward pass written from estool's layout ---


def reference_forward(game, params, obs, t, noise):
    """estool's layout read directly: per layer W (in, out) row-major, b, then log-std if noisy."""
    x = np.append(obs, t / game.time_factor) if game.time_factor > 0 else np.array(obs, float)
    sizes = [x.size] + [h for h in game.layers if h > 0] + [game.output_size]
    pointer = 0
    for index in range(len(sizes) - 1):
        n_in, n_out = sizes[index], sizes[index + 1]
        weights = params[pointer:pointer + n_in * n_out].reshape(n_in, n_out)
        pointer += n_in * n_out
        bias = params[pointer:pointer + n_out]
        pointer += n_out
        x = x @ weights + bias
        if game.output_noise[index]:
            log_std = params[pointer:pointer + n_out]
            pointer += n_out
            if noise is not None:
                x = x + noise[index] * np.exp(0.5 * log_std + game.noise_bias)
        is_output = index == len(sizes) - 2
        if not is_output:
            x = np.maximum(x, 0) if game.activation == "relu" else np.tanh(x)
        elif game.activation == "tanh":
            x = np.tanh(x)
        elif game.activation == "sigmoid":
            x = 1 / (1 + np.exp(-x))
    assert pointer == params.size
    return x


@pytest.mark.parametrize("name", ["bullet_ant", "bullet_racecar", "cartpole_swingup",
                                  "bullet_minitaur_duck_stoc", "bullet_ant_tiny"])
def test_deterministic_action_matches_reference(name):
    game = config.GAMES[name]
    policy = model.make_model(game)
    rng = np.random.default_rng(0)
    params = rng.standard_normal(game.param_count)
    policy.set_model_params(params)
    obs = rng.standard_normal(game.input_size).astype(np.float32)
    action = policy.get_action(obs, 17, deterministic=True)
    np.testing.assert_allclose(action, reference_forward(game, params, obs, 17, None), rtol=1e-12)
    batch = np.stack([obs, obs * 2])
    expected = [reference_forward(game, params, row, 17, None) for row in batch]
    np.testing.assert_allclose(policy.forward(batch, 17, deterministic=True), expected, rtol=1e-12)


def test_noise_uses_the_given_generator_and_layout():
    game = config.GAMES["bullet_minitaur_duck_stoc"]  # noise on all three layers, noise_bias -1
    policy = model.make_model(game)
    params = np.random.default_rng(1).standard_normal(game.param_count) * 0.3
    policy.set_model_params(params)
    obs = np.linspace(-1, 1, game.input_size)
    draws = np.random.default_rng(42)
    noise = [draws.standard_normal(size) for size in (64, 32, 8)]
    expected = reference_forward(game, params, obs, 0, noise)
    np.testing.assert_allclose(policy.get_action(obs, 0, np.random.default_rng(42)), expected, rtol=1e-12)
    with pytest.raises(ValueError, match="stochastic"):
        policy.get_action(obs, 0)


def test_one_hidden_layer_net_ignores_the_third_noise_flag():
    # estool indexes noise flags by layer: bullet_ant_tiny's FFT adds nothing to a 2-layer net.
    game = config.GAMES["bullet_ant_tiny"]
    policy = model.make_model(game)
    assert not policy.is_stochastic
    policy.set_model_params(np.random.default_rng(2).standard_normal(game.param_count))
    obs = np.ones(game.input_size)
    assert np.array_equal(policy.get_action(obs, 3), policy.get_action(obs, 3, deterministic=True))


def test_softmax_samples_in_train_mode_and_takes_argmax_otherwise():
    game = config.Game("softmax_probe", "CartPole-v1", 4, 2, (8, 0), "softmax")
    policy = model.make_model(game)
    params = np.zeros(game.param_count)
    params[-2:] = [0.0, 1.0]  # output bias: probabilities 0.27 and 0.73
    policy.set_model_params(params)
    obs = np.zeros(4)
    assert policy.get_action(obs, 0, deterministic=True) == 1
    rng = np.random.default_rng(0)
    samples = [policy.get_action(obs, 0, rng) for _ in range(2000)]
    assert 0.68 < np.mean(samples) < 0.78


def test_train_mode_noise_changes_rewards_and_eval_mode_does_not():
    game = config.GAMES["bipedhard_stoc"]
    policy = model.make_model(game)
    policy.set_model_params(policy.random_params(np.random.default_rng(4), stdev=0.3))
    env = model.make_env(game)
    mean_action = model.simulate(policy, env, num_episode=1, seed=1, train_mode=False, max_len=30)
    noisy = model.simulate(policy, env, num_episode=1, seed=1, train_mode=True, max_len=30)
    assert mean_action != noisy
    assert model.simulate(policy, env, num_episode=1, seed=1, train_mode=True, max_len=30) == noisy


def test_episode_seed_is_stable_and_distinct():
    seeds = {model.episode_seed(seed, episode) for seed in range(20) for episode in range(20)}
    assert len(seeds) == 400
    assert model.episode_seed(3, 4) == int(np.random.SeedSequence([3, 4]).generate_state(1)[0])
    with pytest.raises(ValueError):
        model.episode_seed(-1, 0)


def test_non_finite_reward_raises_a_clear_error():
    game = config.get_game("Pendulum-v1")
    env = gymnasium.wrappers.TransformReward(model.make_env(game), lambda reward: float("nan"))
    with pytest.raises(model.NonFiniteError, match="non-finite reward"):
        model.simulate(model.make_model(game), env, num_episode=1, seed=0, max_len=5)


def test_non_finite_observation_raises_a_clear_error():
    game = config.get_game("Pendulum-v1")
    env = gymnasium.wrappers.TransformObservation(
        model.make_env(game), lambda obs: obs * np.inf, model.make_env(game).observation_space
    )
    with pytest.raises(model.NonFiniteError, match="observation"):
        model.simulate(model.make_model(game), env, num_episode=1, seed=0, max_len=5)


def test_non_finite_parameters_are_refused():
    policy = model.make_model(config.GAMES["bullet_racecar"])
    params = np.zeros(policy.param_count)
    params[5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        policy.set_model_params(params)
    with pytest.raises(ValueError, match="542"):
        policy.set_model_params(np.zeros(100))
