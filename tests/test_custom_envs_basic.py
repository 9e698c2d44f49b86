"""CartPoleSwingUp and Racecar: gymnasium API, reproducibility, episode length, scores, frames."""

import math
import os
import time

import gymnasium
import numpy as np
import pybullet_data
import pytest
from gymnasium.utils.env_checker import check_env

import custom_envs
from custom_envs.bullet_scene import BulletScene
from custom_envs.cartpole_swingup import CartPoleSwingUpEnv
from custom_envs.racecar import RacecarEnv
from conftest import HAS_DISPLAY

# estool's published CMA-ES model for cartpole_swingup (zoo/cartpole_swingup.cma.json, reported
# score 917.5): 5 inputs -> 10 tanh -> 1 tanh, each layer's (in, out) weights row-major, then biases.
ESTOOL_CARTPOLE_PARAMS = [
    -8.9295, -5.603, -14.3345, 8.329, 17.781, 1.3176, 4.965, -1.0546, 1.5653, 8.1426,
    3.0292, -9.128, 2.2154, -0.8566, 8.4249, 3.2898, -0.4963, 2.3303, -0.3388, 7.1902,
    0.7965, 1.6939, 1.0807, -5.2016, 10.1711, 2.5834, 6.1202, -5.4777, -0.6702, -12.5217,
    -0.0486, -3.2057, 4.1934, -2.7201, -21.3973, -12.506, -0.172, 2.8808, -10.0306, -8.8568,
    -2.5144, -5.9105, 1.6907, 2.5247, -1.683, -2.4005, -13.4399, -1.8358, 6.7264, -0.0158,
    4.2084, -0.3838, -11.9949, 5.1368, 3.3055, -2.4984, -10.6295, 2.249, -0.7245, 2.33,
    4.4807, -0.2342, 6.7905, 6.4676, -10.2785, 12.7565, 4.3914, -4.5724, 0.5489, -4.8281,
    6.298,
]


def estool_cartpole_policy(observation):
    params = np.array(ESTOOL_CARTPOLE_PARAMS)
    hidden = np.tanh(observation @ params[:50].reshape(5, 10) + params[50:60])
    return np.tanh(hidden @ params[60:70].reshape(10, 1) + params[70:71])


def random_policy(action_seed, action_size):
    rng = np.random.default_rng(action_seed)
    return lambda observation: rng.uniform(-1.0, 1.0, action_size)


def run_episode(env, seed, policy):
    """Total reward, number of steps, and the last step's (observation, terminated, truncated)."""
    observation, _ = env.reset(seed=seed)
    total_reward, num_steps = 0.0, 0
    while True:
        observation, reward, terminated, truncated, _ = env.step(policy(observation))
        total_reward += reward
        num_steps += 1
        if terminated or truncated:
            return total_reward, num_steps, (observation, terminated, truncated)


@pytest.fixture
def racecar():
    env = RacecarEnv()
    yield env
    env.close()


# ---------------------------------------------------------------- API


@pytest.mark.parametrize("env_id", ["CartPoleSwingUp-v0", "RacecarBulletEnv-v0"])
def test_check_env_passes_with_every_render_mode(env_id):
    # Made from the registry, the checker also builds the env in each declared render mode,
    # 'human' included, which must fall back to headless where there is no display.
    custom_envs.register_envs()
    env = gymnasium.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("env_id", ["CartPoleSwingUp-v0", "RacecarBulletEnv-v0"])
def test_registered_id_makes_a_working_env(env_id):
    custom_envs.register_envs()
    env = gymnasium.make(env_id)
    observation, info = env.reset(seed=0)
    assert observation in env.observation_space
    observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert observation in env.observation_space and math.isfinite(reward)
    env.close()


# ---------------------------------------------------------------- cartpole


def test_cartpole_same_seed_same_reward_first_episode_included():
    fresh_total = run_episode(CartPoleSwingUpEnv(), 5, random_policy(0, 1))[0]
    env = CartPoleSwingUpEnv()
    run_episode(env, 11, random_policy(1, 1))
    again_total = run_episode(env, 5, random_policy(0, 1))[0]
    other_seed_total = run_episode(env, 6, random_policy(0, 1))[0]
    assert fresh_total == again_total
    assert other_seed_total != fresh_total


def test_cartpole_start_state_is_the_hanging_pole_with_noise():
    env = CartPoleSwingUpEnv()
    starts = np.array([env.reset(seed=seed)[0] for seed in range(200)])
    x, cos_theta = starts[:, 0], starts[:, 2]
    assert abs(x.mean()) < 0.05 and 0.15 < x.std() < 0.25
    assert np.all(cos_theta < -0.7)  # theta = pi +- a few std of 0.2


def test_cartpole_truncates_at_1000_steps_when_the_cart_stays_on_the_track():
    _, num_steps, (observation, terminated, truncated) = run_episode(
        CartPoleSwingUpEnv(), 0, lambda observation: np.zeros(1)
    )
    assert num_steps == 1000 and truncated and not terminated
    assert abs(observation[0]) <= 2.4


def test_cartpole_terminates_when_the_cart_leaves_the_track():
    push_right = lambda observation: np.ones(1)  # noqa: E731
    _, num_steps, (observation, terminated, _) = run_episode(CartPoleSwingUpEnv(), 0, push_right)
    assert terminated and num_steps < 1000
    assert observation[0] > 2.4


def test_cartpole_reward_is_highest_upright_at_the_centre():
    env = CartPoleSwingUpEnv()
    env.reset(seed=0)
    rewards = {}
    for x_m, theta_rad in [(0.0, 0.0), (1.2, 0.0), (0.0, math.pi / 2), (0.0, math.pi)]:
        env._state = (x_m, 0.0, theta_rad, 0.0)
        rewards[x_m, theta_rad] = env.step(np.zeros(1))[1]
    assert rewards[0.0, 0.0] == pytest.approx(1.0)
    assert rewards[1.2, 0.0] == pytest.approx(math.cos(math.pi / 4), abs=1e-3)
    assert rewards[0.0, math.pi / 2] == pytest.approx(0.5, abs=1e-3)
    assert rewards[0.0, math.pi] == pytest.approx(0.0, abs=1e-6)


def test_cartpole_estool_model_scores_as_published_and_random_policies_do_not():
    env = CartPoleSwingUpEnv()
    model_scores = [run_episode(env, seed, estool_cartpole_policy)[0] for seed in range(5)]
    random_scores = [run_episode(env, seed, random_policy(seed, 1))[0] for seed in range(5)]
    assert min(model_scores) > 850  # estool reports about 919 on average over 100 trials
    assert max(random_scores) < 300


def test_cartpole_rgb_frame_shows_cart_and_pole():
    env = CartPoleSwingUpEnv(render_mode="rgb_array", render_width=300, render_height=200)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (200, 300, 3) and frame.dtype == np.uint8
    red = (frame[:, :, 0] > 150) & (frame[:, :, 1] < 100)
    blue = (frame[:, :, 2] > 150) & (frame[:, :, 0] < 100)
    assert red.sum() > 50 and blue.sum() > 20


# ---------------------------------------------------------------- racecar


@pytest.mark.slow
def test_racecar_same_seed_same_reward_first_episode_and_second_instance_included(racecar):
    fresh_total = run_episode(racecar, 7, random_policy(0, 2))[0]
    run_episode(racecar, 8, random_policy(1, 2))
    again_total = run_episode(racecar, 7, random_policy(0, 2))[0]
    other_seed_total = run_episode(racecar, 9, random_policy(0, 2))[0]
    second_env = RacecarEnv()
    second_env_total = run_episode(second_env, 7, random_policy(0, 2))[0]
    second_env.close()
    assert fresh_total == again_total == second_env_total
    assert other_seed_total != fresh_total


def test_racecar_random_episode_lasts_21_actions_with_plausible_negative_score(racecar):
    rewards = []
    racecar.reset(seed=3)
    policy = random_policy(3, 2)
    truncated = False
    while not truncated:
        _, reward, terminated, truncated, _ = racecar.step(policy(None))
        assert not terminated
        rewards.append(reward)
    assert len(rewards) == 21
    assert all(math.isfinite(reward) and -12.0 < reward < 0.0 for reward in rewards)
    assert -200.0 < sum(rewards) < -40.0  # the old env scored about -115 with random actions


def test_racecar_observation_is_the_ball_5_to_7_m_away_in_the_car_frame(racecar):
    bearings = []
    for seed in range(8):
        observation, _ = racecar.reset(seed=seed)
        assert 4.8 < np.hypot(*observation) < 7.2
        bearings.append(math.atan2(observation[1], observation[0]))
    assert np.ptp(bearings) > 2.0  # the ball is placed all around the car


def steer_to_ball(observation):
    return np.array([1.0, np.clip(math.atan2(observation[1], observation[0]), -1.0, 1.0)])


@pytest.mark.slow
def test_racecar_episodes_that_hit_the_ball_do_not_depend_on_earlier_episodes(racecar):
    # Contacts between car and ball made pybullet's results depend on the env's history
    # until contact pairs were sorted; a trainer hands episodes to whichever env is free.
    first = [run_episode(racecar, seed, steer_to_ball)[0] for seed in range(3)]
    for seed in range(100, 106):
        run_episode(racecar, seed, steer_to_ball)
    again = [run_episode(racecar, seed, steer_to_ball)[0] for seed in range(3)]
    assert first == again


def test_racecar_driving_to_the_ball_beats_random_driving(racecar):
    driven = run_episode(racecar, 4, steer_to_ball)[0]
    random_total = run_episode(racecar, 4, random_policy(4, 2))[0]
    assert driven > random_total + 20.0


def test_racecar_reset_restores_instead_of_reloading(racecar):
    racecar.reset(seed=0)  # loads the scene
    start = time.perf_counter()
    for seed in range(5):
        racecar.reset(seed=seed)
    mean_reset_s = (time.perf_counter() - start) / 5
    assert mean_reset_s < 0.05  # loading the stadium alone takes over 0.1 s


def test_racecar_rgb_frame_has_the_requested_shape_and_shows_the_ball():
    env = RacecarEnv(render_mode="rgb_array", render_width=160, render_height=120)
    env.reset(seed=1)
    frame = env.render()
    # Paint the ball red: the next frame from the same camera must gain red pixels.
    env._scene.client.changeVisualShape(env._ball_id, -1, rgbaColor=[1.0, 0.0, 0.0, 1.0])
    red_ball_frame = env.render()
    env.close()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 20.0

    def count_red(image):
        image = image.astype(int)
        return int(((image[:, :, 0] > 120) & (image[:, :, 1] < 60) & (image[:, :, 2] < 60)).sum())

    assert count_red(red_ball_frame) > count_red(frame) + 30




@pytest.mark.skipif(HAS_DISPLAY, reason="a display exists")
def test_racecar_human_mode_without_display_says_why_and_runs_headless(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="needs a display"):
        BulletScene(gui=True)
    with pytest.warns(UserWarning, match="running headless"):
        env = RacecarEnv(render_mode="human")
    try:
        env.reset(seed=1)
        _, reward, _, _, _ = env.step(np.zeros(2, np.float32))
        assert np.isfinite(reward)
    finally:
        env.close()


def test_bullet_scene_builds_once_and_restores_the_saved_state():
    scene = BulletScene()
    built = []

    def build(client):
        built.append(True)
        client.setGravity(0.0, 0.0, -10.0)
        client.loadURDF(os.path.join(pybullet_data.getDataPath(), "sphere2.urdf"), (0.0, 0.0, 2.0))

    assert scene.reset(build) is True
    for _ in range(20):
        scene.client.stepSimulation()
    assert scene.client.getBasePositionAndOrientation(0)[0][2] < 2.0
    assert scene.reset(build) is False
    assert len(built) == 1
    assert scene.client.getBasePositionAndOrientation(0)[0][2] == pytest.approx(2.0)
    frame = scene.render_orbit(
        (0.0, 0.0, 2.0), distance_m=3.0, yaw_deg=0.0, pitch_deg=-20.0, width=64, height=48
    )
    assert frame.shape == (48, 64, 3) and frame.std() > 1.0
    scene.close()
    scene.close()
