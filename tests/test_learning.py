"""The learning mechanisms: observation normalisation, alive-bonus removal, ClipUp, networks from
the command line, --steps budgets and the per-game recipes; end to end over real MPI ranks where
it matters (layouts, resume, replay)."""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import MPIRUN, ROOT, comparable, load, run_train

import config
import es
import model
import mpi.protocol
import training.checks
import training.dispatcher
import training.evolution
import training.jobs
import training.settings
import training.worker

HOPPER = "bullet_hopper"
# The hopper's recipe (pepg + clipup, linear, normalised, no alive bonus) at toy sizes; early
# hopper episodes last 10 to 60 steps, so a generation takes a fraction of a second.
HOPPER_QUICK = [HOPPER, "--eval_steps", "2", "--eval_episodes", "2"]
HOPPER_RUN = "bullet_hopper-h0.pepg.1.8"


def test_observation_stats_merge_in_any_grouping_to_the_moments_of_all_rows():
    rows = np.random.default_rng(0).normal([1.0, -3.0, 0.0], [2.0, 0.5, 1e-4], size=(300, 3))
    whole = model.ObservationStats(3)
    whole.add_episode(rows)
    merged = model.ObservationStats(3)
    for part in np.split(rows, [7, 100, 101, 250]):
        piece = model.ObservationStats(3)
        piece.add_episode(part)
        merged.add(piece)
    assert merged.count == whole.count == 300
    normalization = merged.normalization()
    np.testing.assert_allclose(normalization.mean, rows.mean(axis=0), rtol=1e-12, atol=1e-12)
    # The third value barely varies: its std is floored, so it is scaled by at most 1 / 0.1.
    np.testing.assert_allclose(normalization.std[:2], rows.std(axis=0)[:2], rtol=1e-9)
    assert normalization.std[2] == pytest.approx(np.sqrt(model.ObservationStats.MIN_VARIANCE))
    assert model.ObservationStats(3).normalization() is None


def test_the_policy_sees_normalised_observations_in_both_paths():
    game = config.with_network(config.get_game(HOPPER), ())
    policy = model.make_model(game)
    params = policy.random_params(np.random.default_rng(1), 0.3)
    policy.set_model_params(params)
    observation = np.random.default_rng(2).normal(size=game.input_size)
    normalization = model.ObservationNormalization(np.full(game.input_size, 0.5), np.full(game.input_size, 2.0))
    raw_action = policy.get_action(observation, 3, deterministic=True).copy()
    policy.set_observation_normalization(normalization)
    action = policy.get_action(observation, 3, deterministic=True)
    policy.set_observation_normalization(None)
    assert np.allclose(action, policy.get_action((observation - 0.5) / 2.0, 3, deterministic=True))
    assert not np.allclose(action, raw_action)
    policy.set_observation_normalization(normalization)
    assert np.allclose(policy.forward(observation[None, :], 3)[0], action)


def random_linear_hopper():
    """The hopper's game with a linear policy of random parameters (it falls within a few steps), and its env."""
    game = config.with_network(config.get_game(HOPPER), ())
    policy = model.make_model(game)
    policy.set_model_params(policy.random_params(np.random.default_rng(3), 0.2))
    return game, policy, model.make_env(game)


def test_removing_the_alive_bonus_lowers_training_rewards_by_one_a_step():
    game, policy, env = random_linear_hopper()
    plain, steps = model.simulate(policy, env, num_episode=2, seed=5)
    stats = model.ObservationStats(game.input_size)
    shaped, shaped_steps = model.simulate(policy, env, num_episode=2, seed=5, reward_offset=game.alive_bonus,
                                          observation_stats=stats)
    assert shaped_steps == steps and stats.count == sum(steps)  # every observation the policy saw, no more
    assert np.allclose(np.array(plain) - np.array(shaped), np.array(steps) * 1.0)


def test_fall_penalty_and_progress_weight_shape_training_rewards_only_by_what_they_name():
    game, policy, env = random_linear_hopper()
    plain, steps = model.simulate(policy, env, num_episode=3, seed=5)
    # A random hopper falls (the env terminates its episode) well before 1,000 steps: one penalty an episode.
    assert max(steps) < 1000
    fallen, fallen_steps = model.simulate(policy, env, num_episode=3, seed=5, fall_penalty=100.0)
    assert fallen_steps == steps and np.allclose(np.array(plain) - np.array(fallen), 100.0)
    capped, capped_steps = model.simulate(policy, env, num_episode=3, seed=5, fall_penalty=100.0, max_len=3)
    assert capped_steps == [3, 3, 3] and min(steps) > 3  # capped before it fell: no penalty
    assert np.allclose(capped, model.simulate(policy, env, num_episode=3, seed=5, max_len=3)[0])
    progress = []  # the progress term of every step, as the env reports it
    weighted, _ = model.simulate(policy, env, num_episode=1, seed=5, progress_weight=3.0,
                                 step_callback=lambda: progress.append(env.unwrapped.rewards[1]))
    assert np.isclose(weighted[0] - plain[0], 2.0 * sum(progress[1:]))  # the first call is after the reset


def test_the_bipeds_negative_fall_penalty_cancels_the_minus_100_of_its_falls():
    game = config.with_network(config.get_game("biped"), ())
    policy = model.make_model(game)
    policy.set_model_params(policy.random_params(np.random.default_rng(1), 1.0))
    env = model.make_env(game)
    plain, steps = model.simulate(policy, env, num_episode=2, seed=5)
    assert max(steps) < 1600 and max(plain) < -90  # it falls within 100 steps, and the env charges the fall 100
    recipe_shaped, shaped_steps = model.simulate(policy, env, num_episode=2, seed=5,
                                                 fall_penalty=config.TRAINING_RECIPES["biped"]["fall_penalty"])
    assert shaped_steps == steps and np.allclose(np.array(recipe_shaped) - np.array(plain), 100.0)


def test_the_progress_weight_moves_linearly_between_the_anneal_generations():
    settings = training.settings.parse_settings(["bullet_ant", "--progress_weight", "3", "--progress_weight_final", "1",
                                     "--progress_anneal_start", "10", "--progress_anneal_end", "20"])
    weights = [training.evolution.training_progress_weight(settings, generation) for generation in (0, 10, 15, 20, 99)]
    assert weights == [3.0, 3.0, 2.0, 1.0, 1.0]
    constant = training.settings.parse_settings(["bullet_ant", "--recipe", "0", "--progress_weight", "3"])
    assert training.evolution.training_progress_weight(constant, 99) == 3.0


def test_the_ants_schedule_spans_the_same_candidates_at_every_population():
    """The ants' recipe counts its generations 25-62 at population 128 (--progress_anneal_population): there its
    weights are the very floats of generations 25-62 counted as they come; at population 32 the same weights come
    4 times later, generations 100-248, whatever the layout."""
    def weights(arguments, generations):
        settings = training.settings.parse_settings(["bullet_ant"] + arguments)
        return [training.evolution.training_progress_weight(settings, generation) for generation in generations]

    def as_counted(layout, start, end, generations):  # generations given on the command line: the run's own population
        return weights(layout + ["--progress_anneal_start", str(start), "--progress_anneal_end", str(end)], generations)

    assert training.settings.parse_settings(["bullet_ant"]).progress_anneal_population == 128
    at_128 = weights(["-n", "2", "-t", "64"], range(80))
    assert at_128 == as_counted(["-n", "2", "-t", "64"], 25, 62, range(80))
    assert at_128[25] == 3.0 and 1.0 < at_128[40] < 3.0 and at_128[62] == 1.0
    assert weights(["-n", "2", "-t", "16"], range(0, 320, 4)) == at_128 == weights(["-n", "8", "-t", "4"], range(0, 320, 4))
    assert weights(["-n", "2", "-t", "16"], range(320)) == as_counted(["-n", "2", "-t", "16"], 100, 248, range(320))


def test_generations_given_on_the_command_line_count_the_run_s_own_population():
    recipe = training.settings.parse_settings(["bullet_ant", "-n", "2", "-t", "16"])
    given = training.settings.parse_settings(["bullet_ant", "-n", "2", "-t", "16", "--progress_anneal_end", "62"])
    assert given.progress_anneal_population is None and given.progress_anneal_start == 25
    assert training.evolution.training_progress_weight(recipe, 62) == 3.0
    assert training.evolution.training_progress_weight(given, 62) == 1.0
    assert training.settings.parse_settings(["bullet_ant", "--progress_anneal_end", "9", "--progress_anneal_population",
                                             "64"]).progress_anneal_population == 64
    assert training.settings.parse_settings(["bullet_ant", "--recipe", "0"]).progress_anneal_population is None


def test_the_training_cap_moves_on_the_shaping_schedule_and_caps_the_episodes():
    settings = training.settings.parse_settings(HOPPER_QUICK + ["-t", "2", "--train_max_steps", "4", "--train_max_steps_final", "12",
                                                    "--progress_anneal_start", "10", "--progress_anneal_end", "20"])
    caps = [training.evolution.training_max_steps(settings, generation) for generation in (0, 10, 13, 15, 20, 99)]
    assert caps == [4, 4, 6, 8, 12, 12]
    assert training.evolution.training_max_steps(training.settings.parse_settings([HOPPER, "--train_max_steps", "7"]), 99) == 7
    assert training.evolution.training_max_steps(training.settings.parse_settings([HOPPER, "--recipe", "0"]), 99) is None
    game = training.settings.game_of(settings)
    evolution = training.evolution.new_evolution(settings, game)
    policy, env = model.make_model(game), model.make_env(game)
    digest = evolution.state_digest()
    for generation, cap in ((0, 4), (15, 8), (40, 12)):
        result = training.worker.run_job(1, settings, game, evolution, policy, env,
                               mpi.protocol.Job(generation, 0, 2, 1, False, -1, digest), 0.0)
        assert result.steps == (cap, cap)  # a random hopper stands longer than 12 steps
        evaluation = training.worker.run_job(1, settings, game, evolution, policy, env,
                                   mpi.protocol.Job(generation, 0, 1, 1, True, -1, digest), 0.0)
        assert evaluation.steps[0] > 12  # evaluations play the env's whole episode


def test_clipup_never_exceeds_its_max_speed_and_follows_the_gradient():
    rule = es.ClipUp(3, max_speed=0.5)
    gradient = np.array([3.0, 4.0, 0.0])
    first = rule.step(gradient, 0.1)
    assert np.allclose(first, 0.1 * gradient / 5.0)  # a unit-length gradient times the step size
    for _ in range(100):
        change = rule.step(gradient, 0.1)
    assert np.linalg.norm(change) == pytest.approx(0.5)
    assert np.allclose(change / np.linalg.norm(change), gradient / 5.0)
    default = es.ClipUp(3)
    for _ in range(100):
        change = default.step(gradient, 0.1)
    assert np.linalg.norm(change) == pytest.approx(0.2)  # twice the step size


def test_momentum_and_max_speed_reach_clipup_and_a_longer_memory_follows_a_weak_signal_through_noise():
    settings = training.settings.parse_settings([HOPPER, "--momentum", "0.98", "--max_speed", "0.015"])
    rule = training.evolution.new_evolution(settings, training.settings.game_of(settings)).optimizer._step_rule
    assert (type(rule), rule.momentum, rule.max_speed) == (es.ClipUp, 0.98, 0.015)
    scaled = es.make_optimizer("pepg", 4, 8, update_rule="clipup", momentum=0.5, max_speed=0.3, step_scale=2.0)
    assert (scaled._step_rule.momentum, scaled._step_rule.max_speed) == (0.5, pytest.approx(0.6))  # a length
    assert es.make_optimizer("openes", 4, 8, update_rule="sgd", momentum=0.5)._step_rule.momentum == 0.5
    with pytest.raises(ValueError, match="momentum is an option of the update rule sgd and clipup"):
        es.make_optimizer("pepg", 4, 8, update_rule="adam", momentum=0.5)

    def mean_cosine(momentum, learning_rate):
        """How well the steps follow a signal a third as long as the noise of each gradient (300 steps)."""
        rule, rng, signal, cosines = es.ClipUp(8, momentum=momentum, max_speed=0.2), np.random.default_rng(0), \
            np.eye(8)[0], []
        for _ in range(300):
            change = rule.step(signal + 3.0 * rng.standard_normal(8), learning_rate)
            cosines.append(change @ signal / np.linalg.norm(change))
        return np.mean(cosines[100:])

    # ClipUp's default (step 0.1, cap 0.2) is at its cap with noise alone and keeps about 3 steps' directions;
    # a smaller step under the same cap, with momentum 0.98, averages many more (cosines 0.61 against 0.32).
    assert mean_cosine(0.98, 0.04) > 1.5 * mean_cosine(0.9, 0.1)


def test_rank_fitness_0_and_difference_ranks_weigh_pepgs_pairs_by_their_own_differences():
    def first_step(flags, fitness):
        settings = training.settings.parse_settings([HOPPER, "-n", "2", "-t", "2"] + flags)
        optimizer = training.evolution.new_evolution(settings, training.settings.game_of(settings)).optimizer
        start = optimizer.current_param()
        noise = optimizer.ask()[:2] - start  # rows k and k + 2 are start + noise[k] and start - noise[k]
        optimizer.tell(np.array(fitness))
        return optimizer.current_param() - start, noise

    assert training.settings.parse_settings([HOPPER]).rank_fitness is None  # es.py's preset: ranks
    # Pair 0 gains 10 over its mirror and pair 1 gains 1. Their centred ranks differ by 5/6 and 3/6 (ties share a
    # rank), so ranks weigh the pairs 5 to 3; the fitness itself weighs them 10 to 1; difference ranks 1 to 0.
    for flags, weights in (([], (5, 3)), (["--rank_fitness", "0"], (10, 1)), (["--difference_ranks"], (1, 0))):
        step, noise = first_step(flags, [10.0, 1.0, 0.0, 0.0])
        direction = weights[0] * noise[0] + weights[1] * noise[1]
        assert step / np.linalg.norm(step) == pytest.approx(direction / np.linalg.norm(direction))


@pytest.mark.parametrize("optimizer", ["pepg", "openes"])
def test_clipup_optimizers_climb_a_quadratic_and_restore_exactly(optimizer):
    solver = es.make_optimizer(optimizer, 20, 16, sigma_init=0.1, seed=4, update_rule="clipup",
                               learning_rate=0.05, learning_rate_limit=0.05, weight_decay=0.0)
    target = np.linspace(-1, 1, 20)
    start = np.sum((solver.current_param() - target) ** 2)
    for generation in range(150):
        if generation == 75:
            copy = es.make_optimizer(optimizer, 20, 16, sigma_init=0.1, seed=4, update_rule="clipup",
                                     learning_rate=0.05, learning_rate_limit=0.05, weight_decay=0.0)
            copy.set_state(solver.get_state())
        candidates = solver.ask()
        fitness = -np.sum((candidates - target) ** 2, axis=1)
        solver.tell(fitness)
        if generation >= 75:
            copy.ask()
            copy.tell(fitness)
    assert np.sum((solver.current_param() - target) ** 2) < 0.05 * start
    assert np.array_equal(copy.current_param(), solver.current_param())


def test_the_recipe_fills_what_the_command_line_does_not_give():
    settings = training.settings.parse_settings([HOPPER, "-n", "2", "-t", "16"])
    recipe = config.TRAINING_RECIPES[HOPPER]
    assert (settings.optimizer, settings.hidden, settings.obs_norm, settings.remove_alive_bonus) == (
        recipe["optimizer"], recipe["hidden"], True, 1.0)
    assert settings.update_rule == "clipup" and settings.run_name == "bullet_hopper-h0.pepg.1.32"
    given = training.settings.parse_settings([HOPPER, "--obs_norm", "0", "--hidden", "64,32", "--learning_rate", "0.02"])
    assert (given.obs_norm, given.hidden, given.learning_rate, given.update_rule) == (False, "64,32", 0.02, "clipup")
    # A network from --hidden: random, its hidden search narrow, its step matched to its features' length; the
    # recipe's network settings are for hidden layers, which a linear policy does not have.
    assert (given.init_gain, given.hidden_sigma, given.match_linear_step) == (0.5, 0.1, True)
    network_settings = recipe["network_settings"]
    assert all(getattr(given, name) == value for name, value in network_settings.items())
    assert all(getattr(settings, name) == training.settings.SETTING_DEFAULTS[name] for name in network_settings)
    estool_network = hopper_network = training.settings.parse_settings([HOPPER, "--hidden", "game"])
    assert estool_network.hidden is None and training.settings.game_of(estool_network) is config.get_game(HOPPER)
    assert estool_network.run_name == "bullet_hopper.pepg.1.32"
    # Another optimizer takes the recipe's game settings but none of its optimizer's.
    other = training.settings.parse_settings([HOPPER, "-o", "cma"])
    assert other.obs_norm and other.hidden == "0" and other.update_rule is None and other.sigma_decay is None
    assert (other.init_gain, other.hidden_sigma, other.match_linear_step) == (0.5, 1.0, True)
    # The biped's recipe cancels BipedalWalker's -100 for a fall in training (a negative --fall_penalty).
    biped = training.settings.parse_settings(["biped", "-n", "2", "-t", "16"])
    assert (biped.fall_penalty, biped.sigma_init, biped.run_name) == (-100.0, 0.2, "biped-h0.pepg.1.32")
    # Games without a recipe keep the global defaults, estool's network included.
    plain = training.settings.parse_settings(["cartpole_swingup"])
    assert not plain.obs_norm and plain.hidden is None and plain.run_name == "cartpole_swingup.cma.1.32"
    # --recipe 0: a game with a recipe gets those defaults too.
    without = training.settings.parse_settings([HOPPER, "--recipe", "0"])
    assert dataclasses.replace(without, recipe=True) == training.settings.Settings(game=HOPPER)
    assert without.run_name == "bullet_hopper.cma.1.32" and training.settings.game_of(without) is config.get_game(HOPPER)
    # The named ant trains the ant's recipe without estool's time input (AntBulletEnv-v0 never had one) and with
    # a narrower search.
    ant, ant_by_id = training.settings.parse_settings(["bullet_ant", "-n", "2", "-t", "64"]), training.settings.parse_settings(
        ["AntBulletEnv-v0", "-n", "2", "-t", "64"])
    assert ant.run_name == "bullet_ant-h0-notime.pepg.1.128" and training.settings.game_of(ant).time_factor == 0
    assert (ant.sigma_init, ant_by_id.sigma_init) == (0.03, 0.04)
    # A network on the ant starts and searches as on the hopper.
    ant_network = training.settings.parse_settings(["bullet_ant", "--hidden", "game"])
    assert (ant_network.init_gain, ant_network.match_linear_step, ant_network.hidden_sigma) == (0.5, True, 0.1) == (
        hopper_network.init_gain, hopper_network.match_linear_step, hopper_network.hidden_sigma)
    assert dataclasses.replace(ant, game="AntBulletEnv-v0", time_input=None, sigma_init=0.04) == ant_by_id


def test_the_racecar_s_recipe_is_the_card_s_cma_on_estool_s_network_from_a_random_start_over_4_episodes():
    card = training.settings.parse_settings(["bullet_racecar", "-o", "cma", "-n", "8", "-t", "4"])
    assert (card.optimizer, card.hidden, card.init_gain, card.num_episode) == ("cma", None, 0.5, 4)
    assert card.run_name == "bullet_racecar.cma.4.32" and training.settings.game_of(card) is config.get_game(
        "bullet_racecar")
    assert training.settings.parse_settings(["bullet_racecar", "-e", "1"]).num_episode == 1
    # Measured with CMA-ES only: another optimizer, or no recipe, trains as estool did.
    for other in (["-o", "pepg"], ["--recipe", "0"]):
        plain = training.settings.parse_settings(["bullet_racecar"] + other)
        assert (plain.init_gain, plain.num_episode) == (0.0, 1), other


def test_a_recipe_s_setting_yields_to_the_command_line_s_choice_of_another_that_excludes_it(monkeypatch):
    """A recipe whose networks pair their seeds, and a command line that asks for common seeds: the run takes the
    command line's, where both would be refused in one line."""
    recipe = dict(config.TRAINING_RECIPES[HOPPER], network_settings={"hidden_sigma": 0.1, "paired_seeds": True})
    monkeypatch.setattr(config, "TRAINING_RECIPES", {HOPPER: recipe})
    paired = training.settings.parse_settings([HOPPER, "--hidden", "64"])
    assert paired.paired_seeds and not paired.common_seeds and paired.hidden_sigma == 0.1
    common = training.settings.parse_settings([HOPPER, "--hidden", "64", "--common_seeds"])
    assert common.common_seeds and not common.paired_seeds and common.hidden_sigma == 0.1
    assert training.checks.setting_rule_refusals(common, training.settings.game_of(common)) == []
    assert training.settings.parse_settings([HOPPER, "--hidden", "64", "--common_seeds", "0"]).paired_seeds
    both = training.settings.parse_settings([HOPPER, "--hidden", "64", "--common_seeds", "--paired_seeds"])
    assert [message for message in training.checks.setting_rule_refusals(both, training.settings.game_of(both))
            if "pick one" in message] == [training.settings.EXCLUSIVE_SETTINGS[("common_seeds", "paired_seeds")]]
    # A linear policy takes none of the network settings, and neither does another optimizer's network.
    assert not training.settings.parse_settings([HOPPER]).paired_seeds
    assert not training.settings.parse_settings([HOPPER, "--hidden", "64", "-o", "openes"]).paired_seeds


def test_the_learning_rate_decays_to_its_limit_and_is_constant_without_a_decay():
    import numpy as np

    def rates(*flags):
        settings = training.settings.parse_settings(["cartpole_swingup", "-o", "pepg", "--learning_rate", "0.04"] + list(flags))
        evolution = training.evolution.new_evolution(settings, training.checks.check_values(settings))
        seen = []
        for _ in range(4):
            evolution.candidates()
            evolution.conclude(np.arange(settings.popsize, dtype=float), None, -1, retrain=False)
            seen.append(evolution.optimizer.learning_rate)
        return seen

    assert rates() == [0.04] * 4
    assert rates("--learning_rate_decay", "0.5", "--learning_rate_limit", "0.01") == [0.02, 0.01, 0.01, 0.01]


@pytest.mark.parametrize("arguments, message", [
    (["cartpole_swingup", "--remove_alive_bonus"], "pays no alive bonus"),
    (["bullet_hopper", "--remove_alive_bonus", "1.5"], "expected a fraction from 0 to 1"),
    (["cartpole_swingup", "--hidden", "64,x"], "expected layer sizes"),
    (["cartpole_swingup", "--hidden", "-3"], "expected layer sizes"),
    (["cartpole_swingup", "-o", "cma", "--update_rule", "clipup"], "does not apply to -o cma; it applies to -o pepg, -o openes"),
    (["cartpole_swingup", "-o", "pepg", "--learning_rate", "0"], "--learning_rate must be from 1e-09 to 1000"),
    (["cartpole_swingup", "--steps", "0"], "--steps must be at least 1"),
    (["cartpole_swingup", "-o", "pepg", "--learning_rate_decay", "1.5"], "--learning_rate_decay must be in (0, 1]"),
    (["cartpole_swingup", "-o", "pepg", "--learning_rate_limit", "-1"], "--learning_rate_limit must be from 1e-09"),
    (["cartpole_swingup", "-o", "cma", "--learning_rate_decay", "0.99"], "does not apply to -o cma"),
    (["cartpole_swingup", "-o", "pepg", "--learning_rate_decay", "0.99"], "--learning_rate_decay needs --learning_rate_limit"),
    (["cartpole_swingup", "-o", "pepg", "--top_directions", "0"], "--top_directions must be a share in (0, 1]"),
    (["cartpole_swingup", "-o", "pepg", "--top_directions", "nan"], "--top_directions must be a share in (0, 1]"),
    (["cartpole_swingup", "-o", "openes", "--top_directions", "0.5"], "does not apply to -o openes; it applies to -o pepg"),
    (["cartpole_swingup", "-o", "pepg", "--sigma_alpha", "-0.1"], "--sigma_alpha must be from 0 to 1"),
    (["cartpole_swingup", "-o", "cma", "--sigma_alpha", "0"], "does not apply to -o cma; it applies to -o pepg, -o ses"),
    (["cartpole_swingup", "--init_gain", "-0.5"], "--init_gain must be from 0 to 100"),
    (["cartpole_swingup", "--init_gain", "nan"], "--init_gain must be from 0 to 100"),
    (["cartpole_swingup", "--readout_gain", "-1"], "--readout_gain must be from 0 to 100"),
    (["bullet_hopper", "--hidden", "8", "--init_gain", "1e-5"], "features are 1.36e+05 times shorter than the "
                                                                "observations, beyond 100: raise --init_gain"),
    (["cartpole_swingup", "-o", "pepg", "--hidden_sigma", "0"], "--hidden_sigma must be from 1e-06 to 1"),
    (["cartpole_swingup", "-o", "pepg", "--hidden_sigma", "1.5"], "--hidden_sigma must be from 1e-06 to 1"),
    (["cartpole_swingup", "-o", "cma", "--hidden_sigma", "0.1"], "does not apply to -o cma; it applies to -o pepg, "
                                                                 "-o ses, -o snes"),
    (["cartpole_swingup", "--activation", "swish"], "invalid choice"),
    (["cartpole_swingup", "--progress_weight", "3"], "is not one of pybullet's walkers"),
    (["bullet_hopper", "--train_max_steps", "0"], "--train_max_steps must be at least 1"),
    (["bullet_hopper", "--recipe", "0", "--train_max_steps_final", "500"], "give --train_max_steps too"),
    (["bullet_hopper", "--fall_penalty", "nan"], "--fall_penalty must be a finite number"),
    (["bullet_hopper", "--progress_anneal_start", "9", "--progress_anneal_end", "3"], "0 <= start <= end"),
    (["cartpole_swingup", "--progress_weight_final", "2"], "is not one of pybullet's walkers"),
    (["bullet_hopper", "-o", "cma", "--paired_seeds"], "-o cma samples no mirrored pairs"),
    (["bullet_hopper", "-o", "openes", "--antithetic", "0", "--paired_seeds"], "drop one of the two"),
    (["bullet_hopper", "--paired_seeds", "--common_seeds"], "pick one"),
    (["bullet_hopper", "--update_rule", "adam", "--momentum", "0.95"], "--momentum is an option of --update_rule sgd"),
    (["bullet_hopper", "--update_rule", "sgd", "--max_speed", "0.1"], "give --update_rule clipup or drop --max_speed"),
    (["bullet_hopper", "--momentum", "1"], "--momentum must be from 0 to 0.999"),
    (["bullet_hopper", "-o", "cma", "--rank_fitness", "0"], "--rank_fitness does not apply to -o cma"),
    (["bullet_hopper", "-o", "openes", "--difference_ranks"], "--difference_ranks does not apply to -o openes"),
])
def test_bad_learning_flags_are_one_line_errors(tmp_path, arguments, message):
    completed = run_train(arguments, tmp_path, expect_status=2)
    assert message in completed.stderr and "Traceback" not in completed.stderr
    assert len(completed.stderr.strip().splitlines()) == 1, completed.stderr


def hopper_history(log_dir, name=HOPPER_RUN):
    return comparable(load(log_dir, name, ".hist.json"))


def test_a_pybullet_episode_does_not_depend_on_the_episode_its_env_played_before():
    """Generation 1 of the hopper's recipe at population 8 (seed 2): candidate 6 scored -7.26 in a fresh env
    and -6.92 after candidate 3's episode, -6.81 after evaluation episode 0, before model.make_env settled
    pybullet's contacts on every reset (SettledBulletContacts). Now it scores the same after any of them."""
    settings = training.settings.parse_settings(HOPPER_QUICK + ["-s", "2", "-n", "2", "-t", "4"])
    game = training.settings.game_of(settings)
    evolution = training.evolution.new_evolution(settings, game)

    def played(job, env):
        return training.worker.run_job(1, settings, game, evolution, policy, env, job, 0.0)

    policy, env = model.make_model(game), model.make_env(game)
    assert isinstance(env, model.SettledBulletContacts)
    digest = evolution.state_digest()
    first = training.dispatcher.summarise(settings, [played(mpi.protocol.Job(0, index, 1, 1, False, -1, digest), env)
                                       for index in range(settings.popsize)])
    evolution.conclude(first.fitness, None, first.episode_cap, False, first.observation_stats)
    digest = evolution.state_digest()

    def job(index, evaluation=False):
        return mpi.protocol.Job(1, index, 1, 1, evaluation, -1 if evaluation else evolution.episode_cap, digest)

    fresh = played(job(6), model.make_env(game)).episode_rewards
    for before in [job(index) for index in range(settings.popsize)] + [job(0, True), job(1, True)]:
        env = model.make_env(game)
        played(before, env)
        assert played(job(6), env).episode_rewards == fresh, before


def test_paired_seeds_give_both_sides_of_a_mirrored_pair_one_episode_and_each_pair_its_own():
    """pepg at population 8 (4 mirrored pairs, rows k and k + 4) with a sigma so small that the two sides of a
    pair are one policy: with --paired_seeds they play the same hopper episode, without it different ones."""

    def rewards(flags):
        settings = training.settings.parse_settings(HOPPER_QUICK + ["-n", "2", "-t", "4", "--sigma_init", "1e-9",
                                                                    "--init_gain", "1"] + flags)
        game = training.settings.game_of(settings)
        evolution = training.evolution.new_evolution(settings, game)
        job = mpi.protocol.Job(0, 0, settings.popsize, 1, False, -1, evolution.state_digest())
        seeds = [training.jobs.candidate_seed(settings, evolution.optimizer, job, row) for row in range(8)]
        result = training.worker.run_job(1, settings, game, evolution, model.make_model(game), model.make_env(game),
                                         job, 0.0)
        return seeds, [episode[0] for episode in result.episode_rewards]

    seeds, paired = rewards(["--paired_seeds"])
    assert seeds[:4] == seeds[4:] and len(set(seeds)) == 4
    assert paired[:4] == pytest.approx(paired[4:], abs=1e-3) and len(set(np.round(paired, 3))) == 4
    seeds, own = rewards([])
    assert len(set(seeds)) == 8 and own[:4] == paired[:4]  # the first sides keep their seeds
    assert all(abs(plus - minus) > 1e-2 for plus, minus in zip(own[:4], own[4:]))


@pytest.mark.slow
def test_normalised_history_does_not_depend_on_the_layout(tmp_path):
    layouts = [(["-n", "1", "-t", "8"], ()), (["-n", "2", "-t", "4"], ()), (["-n", "4", "-t", "2"], MPIRUN + ("-n", "3"))]
    histories, normalizations = [], []
    for index, (layout, launcher) in enumerate(layouts):
        run_train(HOPPER_QUICK + ["--generations", "4", "-s", "2"] + layout, tmp_path / str(index), launcher)
        histories.append(hopper_history(tmp_path / str(index), HOPPER_RUN + ".seed2"))
        normalizations.append(load(tmp_path / str(index), HOPPER_RUN + ".seed2", ".json")["observation_normalization"])
    assert histories[0] == histories[1] == histories[2] and len(histories[0]) == 4
    assert normalizations[0] == normalizations[1] == normalizations[2]
    assert len(normalizations[0]["mean"]) == 15 and min(normalizations[0]["std"]) > 0


@pytest.mark.slow
def test_normalised_resume_equals_the_uninterrupted_run_and_counts_steps(tmp_path):
    run_train(HOPPER_QUICK + ["-n", "2", "-t", "4", "--generations", "5"], tmp_path / "straight")
    # Started with --fresh (as bench/learning.py starts its runs), which the checkpoint keeps: resumed all the same.
    run_train(HOPPER_QUICK + ["-n", "2", "-t", "4", "--generations", "2", "--fresh"], tmp_path / "resumed")
    run_train(HOPPER_QUICK + ["-n", "4", "-t", "2", "--generations", "5", "--resume"], tmp_path / "resumed")
    assert hopper_history(tmp_path / "straight") == hopper_history(tmp_path / "resumed")
    straight = load(tmp_path / "straight", HOPPER_RUN, ".json")
    assert straight == {**load(tmp_path / "resumed", HOPPER_RUN, ".json"), "meta": straight["meta"]}
    history = load(tmp_path / "straight", HOPPER_RUN, ".hist.json")
    rows = [dict(zip(history["columns"], row)) for row in history["rows"]]
    assert rows[-1]["train_steps_total"] == sum(row["train_steps"] for row in rows)
    # Evaluations are counted apart: the generations with one took more steps than they trained.
    assert all(row["steps"] > row["train_steps"] for row in rows if row["eval_score"] is not None)


@pytest.mark.slow
def test_pepgs_options_keep_one_history_for_every_layout_and_across_a_resume(tmp_path):
    """--top_directions 0.5 (2 of the 4 pairs of population 8), --sigma_alpha 0, --paired_seeds, --difference_ranks
    and ClipUp's --momentum and --max_speed over real MPI ranks: one run straight, one stopped at generation 2 and resumed on
    another layout, equal; sigma stays the recipe's 0.04 (its decay is 1); the same run following every pair, its
    sigma adapted, is another history."""
    top = HOPPER_QUICK + ["--top_directions", "0.5", "--sigma_alpha", "0", "--paired_seeds", "--momentum", "0.95",
                          "--max_speed", "0.02", "--difference_ranks"]
    run_train(top + ["-n", "2", "-t", "4", "--generations", "4"], tmp_path / "straight")
    run_train(top + ["-n", "1", "-t", "8", "--generations", "2"], tmp_path / "resumed")
    run_train(top + ["-n", "4", "-t", "2", "--generations", "4", "--resume"], tmp_path / "resumed", MPIRUN + ("-n", "3"))
    run_train(HOPPER_QUICK + ["-n", "2", "-t", "4", "--generations", "4"], tmp_path / "every_pair")
    straight = hopper_history(tmp_path / "straight")
    assert straight == hopper_history(tmp_path / "resumed") and len(straight) == 4
    assert straight != hopper_history(tmp_path / "every_pair")
    sigma = load(tmp_path / "straight", HOPPER_RUN, ".hist.json")["columns"].index("sigma")
    assert [row[sigma] for row in load(tmp_path / "straight", HOPPER_RUN, ".hist.json")["rows"]] == [0.04] * 4
    assert [row[sigma] for row in load(tmp_path / "every_pair", HOPPER_RUN, ".hist.json")["rows"]][-1] != 0.04
    assert load(tmp_path / "straight", HOPPER_RUN, ".json")["params"] == \
        load(tmp_path / "resumed", HOPPER_RUN, ".json")["params"]


def test_a_random_start_draws_every_layers_weights_and_from_the_run_seed_alone():
    game = config.with_network(config.get_game(HOPPER), (8, 4))
    assert not game.starting_params(0.0, np.random.default_rng(0)).any()  # estool's zero start
    start = game.starting_params(2.0, np.random.default_rng(5))
    assert np.array_equal(start, game.starting_params(2.0, np.random.default_rng(5)))
    policy = model.make_model(game)
    policy.set_model_params(start)
    (first, first_bias, _, _), (second, second_bias, _, _), (last, last_bias, _, _) = policy.layers
    assert first.shape == (16, 8) and second.shape == (8, 4) and last.shape == (4, 3)
    assert first.all() and second.all() and last.all() and not (first_bias.any() or second_bias.any() or
                                                                 last_bias.any())
    assert abs(first.std() * np.sqrt(16) / 2.0 - 1) < 0.25 and abs(second.std() * np.sqrt(8) / 2.0 - 1) < 0.5
    assert abs(last.std() * np.sqrt(4) / 2.0 - 1) < 0.6
    # Drawn layer by layer from the first: the hidden weights are the draws of a start with the output at 0.
    rng = np.random.default_rng(5)
    assert np.array_equal(first.ravel(), rng.standard_normal(16 * 8) * (2.0 / np.sqrt(16)))
    # The output layer is not at 0, so the first policy acts, and a change of a hidden weight moves its actions.
    states = np.random.default_rng(0).standard_normal((3, 15))
    actions = policy.forward(states, 0)
    assert actions.any()
    moved = start.copy()
    moved[0] += 0.1
    policy.set_model_params(moved)
    assert not np.array_equal(policy.forward(states, 0), actions)
    # --readout_gain 0: the same hidden weights, the output layer at 0, so the first policy acts nothing.
    quiet = game.starting_params(2.0, np.random.default_rng(5), 0.0)
    hidden_count = 16 * 8 + 8 + 8 * 4 + 4
    assert np.array_equal(quiet[:hidden_count], start[:hidden_count]) and not quiet[hidden_count:].any()
    policy.set_model_params(quiet)
    assert not policy.forward(states, 0).any()
    # A linear policy has nothing to draw.
    assert not config.with_network(config.get_game(HOPPER), ()).starting_params(1.0, np.random.default_rng(5)).any()
    # estool's hopper network (75, 15) evolves its output noise: a random start gives it a small std, the zero
    # start estool's log-std of 0 (a std of 1).
    estool = config.get_game(HOPPER)
    assert estool.layer_is_noisy(2) and estool.param_count == 16 * 75 + 75 + 75 * 15 + 15 + 15 * 3 + 3 + 3
    drawn = estool.starting_params(1.0, np.random.default_rng(1))
    assert np.count_nonzero(drawn) == 16 * 75 + 75 * 15 + 15 * 3 + 3 and not drawn[16 * 75:16 * 75 + 75].any()
    assert not drawn[-6:-3].any()  # the output biases
    noisy = model.make_model(estool)
    noisy.set_model_params(drawn)
    assert np.allclose(noisy.layers[-1][2], config.RANDOM_START_NOISE_STD)
    noisy.set_model_params(estool.starting_params(0.0, None))
    assert np.array_equal(noisy.layers[-1][2], np.ones(3))


@pytest.mark.slow
def test_a_random_start_keeps_one_history_for_every_layout_and_across_a_resume(tmp_path):
    """--hidden 4 --init_gain 1 through the recipe's network settings (paired seeds, each pair's own difference) over
    real MPI ranks: straight, and stopped at generation 2 then resumed on another layout under mpiexec, equal; started
    at zero, the same network plays another history; another run seed draws another start."""
    hidden = HOPPER_QUICK + ["--hidden", "4", "--init_gain", "1"]
    recipe = training.settings.parse_settings(hidden)
    assert recipe.paired_seeds and recipe.rank_fitness is False and recipe.hidden_sigma == 0.1
    name = "bullet_hopper-h4.pepg.1.8"
    run_train(hidden + ["-n", "2", "-t", "4", "--generations", "3"], tmp_path / "straight")
    run_train(hidden + ["-n", "1", "-t", "8", "--generations", "2"], tmp_path / "resumed")
    run_train(hidden + ["-n", "4", "-t", "2", "--generations", "3", "--resume"], tmp_path / "resumed", MPIRUN + ("-n", "3"))
    run_train(HOPPER_QUICK + ["--hidden", "4", "--init_gain", "0", "-n", "2", "-t", "4", "--generations", "3"],
              tmp_path / "zero")
    straight = hopper_history(tmp_path / "straight", name)
    assert straight == hopper_history(tmp_path / "resumed", name) and len(straight) == 3
    assert straight != hopper_history(tmp_path / "zero", name)
    params = load(tmp_path / "straight", name, ".json")["params"]
    assert params == load(tmp_path / "resumed", name, ".json")["params"]
    assert np.count_nonzero(params[:16 * 4]) == 16 * 4  # the first layer's weights: drawn, then moved
    settings = training.settings.parse_settings(hidden + ["-n", "2", "-t", "4", "-s", "1"])
    other_seed = training.evolution.new_evolution(settings, training.settings.game_of(settings)).optimizer.current_param()
    settings = training.settings.parse_settings(hidden + ["-n", "2", "-t", "4"])
    this_seed = training.evolution.new_evolution(settings, training.settings.game_of(settings)).optimizer.current_param()
    assert np.count_nonzero(this_seed) == np.count_nonzero(other_seed) == 16 * 4 + 4 * 3  # every layer's weights
    assert not np.array_equal(this_seed, other_seed)


@pytest.mark.parametrize("optimizer", ["pepg", "snes"])
def test_hidden_sigma_narrows_the_hidden_layers_search_only(optimizer):
    """--hidden_sigma 0.1: the hidden layers' numbers start at a tenth of --sigma_init, the output layer's (weights,
    biases, noise log-stds) at --sigma_init; a linear policy, and the default 1, search with one sigma; the hopper's
    recipe gives 0.1 to its own optimizer (pepg) only."""
    estool = config.get_game(HOPPER)  # 75, 15 hidden units and output noise
    scale = estool.sigma_scale(0.1)
    hidden = 16 * 75 + 75 + 75 * 15 + 15
    assert scale.shape == (estool.param_count,) and (scale[:hidden] == 0.1).all() and (scale[hidden:] == 1).all()
    assert (config.with_network(estool, ()).sigma_scale(0.1) == 1).all()
    arguments = [HOPPER, "--hidden", "8", "--init_gain", "1", "-o", optimizer, "--sigma_init", "0.04", "-n", "2",
                 "-t", "4", "--match_linear_step", "0"]
    for given, hidden_sigma in ((["--hidden_sigma", "0.1"], 0.004), (["--hidden_sigma", "1"], 0.04),
                                (["--recipe", "0"], 0.04), ([], 0.004 if optimizer == "pepg" else 0.04)):
        settings = training.settings.parse_settings(arguments + given)
        sigma = training.evolution.new_evolution(settings, training.settings.game_of(settings)).optimizer.sigma
        assert sigma.shape == (16 * 8 + 8 + 8 * 3 + 3,)
        assert np.allclose(sigma[:16 * 8 + 8], hidden_sigma) and np.allclose(sigma[16 * 8 + 8:], 0.04)
    population = es.make_optimizer(optimizer, 4, 8, sigma_init=0.5, sigma_scale=[1, 1, 0.01, 0.01], seed=3).ask()
    spread = np.abs(population - population.mean(axis=0)).max(axis=0)
    assert (spread[2:] < 0.05).all() and (spread[:2] > 0.05).all()
    with pytest.raises(ValueError, match="sigma_scale must be > 0"):
        es.make_optimizer(optimizer, 2, 8, sigma_scale=[1, 0])


def test_match_linear_step_scales_sigma_and_the_learning_rate_by_the_length_of_the_start_networks_features():
    """--match_linear_step: sigma_init, the learning rate and their floors times sqrt(observations) / the rms
    length of the features the start's output layer reads, on standard normal observations at step 0; 1 for a
    linear policy, a zero start and without the flag; cma scales its sigma only."""
    arguments = [HOPPER, "--hidden", "game", "-n", "2", "-t", "4", "--match_linear_step", "1"]
    settings, game = settings_and_game(arguments)
    start = game.starting_params(settings.init_gain, np.random.default_rng(
        training.evolution.episode_job_seed(0, training.evolution.START_STREAM, 0, 0)))
    rows = np.random.default_rng(training.evolution.episode_job_seed(0, training.evolution.START_STREAM, 0, 1)
                                 ).standard_normal((training.evolution.FEATURE_PROBE_ROWS, 15))
    first, second = start[:16 * 75].reshape(16, 75), start[16 * 75 + 75:16 * 75 + 75 + 75 * 15].reshape(75, 15)
    features = np.tanh(np.tanh(np.hstack([rows, np.zeros((len(rows), 1))]) @ first) @ second)  # biases 0, time 0
    expected = np.sqrt(15 / np.mean(np.sum(features ** 2, axis=1)))
    scale = training.evolution.linear_step_scale(settings, game, start)
    assert scale == float("%.3g" % expected) and 4 < scale < 7  # estool's 75-15 network reads short features
    pepg = training.evolution.new_evolution(settings, game).optimizer
    assert pepg.learning_rate == pepg.learning_rate_limit == pytest.approx(0.0075 * scale)
    assert pepg.sigma_limit == pytest.approx(0.02 * scale)  # pepg's preset floor
    assert np.allclose(pepg.sigma[:16 * 75 + 75 + 75 * 15 + 15], 0.004 * scale) and np.allclose(pepg.sigma[-48:],
                                                                                                0.04 * scale)
    cma = training.evolution.new_evolution(*settings_and_game(arguments + ["-o", "cma"])).optimizer
    assert cma.sigma_init == pytest.approx(0.1 * scale)
    policy = model.make_model(game)
    policy.set_model_params(start)
    assert np.allclose(policy.last_hidden_features(rows[:5], 0), features[:5])
    for other in (["--match_linear_step", "0"], ["--init_gain", "0"], ["--hidden", "0"]):
        settings, game = settings_and_game(arguments + other)
        optimizer = training.evolution.new_evolution(settings, game).optimizer
        assert optimizer.learning_rate == 0.0075 and optimizer.sigma.max() == 0.04, other
    linear = model.make_model(config.with_network(config.get_game(HOPPER), ()))  # its input rows, time included
    assert np.array_equal(linear.last_hidden_features(rows[:2], 500), np.hstack([rows[:2], [[0.5], [0.5]]]))


def settings_and_game(arguments):
    settings = training.settings.parse_settings(arguments)
    return settings, training.settings.game_of(settings)


@pytest.mark.slow
def test_hidden_sigma_and_a_matched_step_keep_one_history_for_every_layout_and_across_a_resume(tmp_path):
    """--hidden 4 --init_gain 1 --hidden_sigma 0.1 --match_linear_step 1 over real MPI ranks: straight, and stopped
    at generation 2 then resumed on another layout under mpiexec, equal; with one sigma for all and the step as
    given (estool's), another history."""
    narrow = HOPPER_QUICK + ["--hidden", "4", "--init_gain", "1", "--hidden_sigma", "0.1", "--match_linear_step", "1"]
    name = "bullet_hopper-h4.pepg.1.8"
    run_train(narrow + ["-n", "2", "-t", "4", "--generations", "3"], tmp_path / "straight")
    run_train(narrow + ["-n", "1", "-t", "8", "--generations", "2"], tmp_path / "resumed")
    run_train(narrow + ["-n", "4", "-t", "2", "--generations", "3", "--resume"], tmp_path / "resumed", MPIRUN + ("-n", "3"))
    run_train(HOPPER_QUICK + ["--hidden", "4", "--init_gain", "1", "--hidden_sigma", "1", "--match_linear_step", "0",
                              "-n", "2", "-t", "4", "--generations", "3"], tmp_path / "one_sigma")
    straight = hopper_history(tmp_path / "straight", name)
    assert straight == hopper_history(tmp_path / "resumed", name) and len(straight) == 3
    assert straight != hopper_history(tmp_path / "one_sigma", name)
    assert load(tmp_path / "straight", name, ".json")["params"] == load(tmp_path / "resumed", name, ".json")["params"]


@pytest.mark.slow
def test_a_schedule_counted_at_another_population_keeps_one_history_for_every_layout_and_across_a_resume(tmp_path):
    """The progress weight moved from 3 to 1 over generations 1-3 of population 16 (--progress_anneal_population),
    which at population 8 are generations 2-6, over real MPI ranks: straight, and stopped at generation 3 then
    resumed on another layout under mpiexec, equal; counted at the run's own population, another history."""
    schedule = HOPPER_QUICK + ["--progress_weight", "3", "--progress_weight_final", "1", "--progress_anneal_start",
                               "1", "--progress_anneal_end", "3"]
    run_train(schedule + ["--progress_anneal_population", "16", "-n", "2", "-t", "4", "--generations", "5"],
              tmp_path / "straight")
    run_train(schedule + ["--progress_anneal_population", "16", "-n", "1", "-t", "8", "--generations", "3"],
              tmp_path / "resumed")
    run_train(schedule + ["--progress_anneal_population", "16", "-n", "4", "-t", "2", "--generations", "5",
                          "--resume"], tmp_path / "resumed", MPIRUN + ("-n", "3"))
    run_train(schedule + ["-n", "2", "-t", "4", "--generations", "5"], tmp_path / "own_population")
    straight = hopper_history(tmp_path / "straight")
    assert straight == hopper_history(tmp_path / "resumed") and len(straight) == 5
    own = hopper_history(tmp_path / "own_population")
    assert straight[:2] == own[:2] and straight != own  # the weights part at generation 2
    assert load(tmp_path / "straight", HOPPER_RUN, ".json")["params"] == \
        load(tmp_path / "resumed", HOPPER_RUN, ".json")["params"]


@pytest.mark.slow
def test_steps_budget_stops_the_run_and_a_resume_counts_the_steps_it_has(tmp_path):
    first = run_train(HOPPER_QUICK + ["-n", "2", "-t", "4", "--steps", "1500"], tmp_path)
    assert "training steps taken (--steps 1500)" in first.stdout
    totals = train_steps_totals(tmp_path)
    assert totals[-1] >= 1500 > totals[-2]
    again = run_train(HOPPER_QUICK + ["-n", "2", "-t", "4", "--steps", "1500", "--resume"], tmp_path)
    assert "training steps taken" in again.stdout
    assert len(load(tmp_path, HOPPER_RUN, ".hist.json")["rows"]) == len(totals)  # nothing left to do
    # --steps is the resume's own, as --generations is: a larger budget takes the run on from where it stopped.
    further = run_train(HOPPER_QUICK + ["-n", "2", "-t", "4", "--steps", "3000", "--resume"], tmp_path)
    assert "training steps taken (--steps 3000)" in further.stdout and "is ignored" not in further.stdout
    longer = train_steps_totals(tmp_path)
    assert longer[:len(totals)] == totals and longer[-1] >= 3000 > longer[-2]


def train_steps_totals(log_dir):
    """The hopper run's training steps so far, after each generation of its history."""
    history = load(log_dir, HOPPER_RUN, ".hist.json")
    return [row[history["columns"].index("train_steps_total")] for row in history["rows"]]


def replay(game, path, *extra):
    completed = subprocess.run([sys.executable, os.path.join(ROOT, "model.py"), game, str(path), *extra],
                               cwd=ROOT, capture_output=True, text=True, timeout=120)
    return completed


def test_files_carry_the_network_and_normalisation_and_model_py_replays_them(tmp_path):
    run_train(HOPPER_QUICK + ["-n", "2", "-t", "4", "--generations", "4"], tmp_path)
    best_path = tmp_path / (HOPPER_RUN + ".best.json")
    best = json.loads(best_path.read_text())
    assert best["network"]["hidden"] == [] and len(best["params"]) == 15 * 3 + 3 + 3  # obs + time input -> 3
    assert best["observation_normalization"] is not None
    replayed = replay(HOPPER, best_path, "--episodes", "2")
    assert replayed.returncode == 0, replayed.stderr
    # The replay uses the file's statistics: without them the same parameters play differently.
    raw = dict(best, observation_normalization=None)
    (tmp_path / "raw.json").write_text(json.dumps(raw))
    replayed_raw = replay(HOPPER, tmp_path / "raw.json", "--episodes", "2")
    assert replayed_raw.returncode == 0 and replayed_raw.stdout != replayed.stdout
    # And its score is the one the workers saw: the same episodes replayed in-process.
    loaded = model.load_param_file(str(best_path), config.get_game(HOPPER))
    rewards, _ = model.simulate(loaded.policy(), model.make_env(loaded.game), num_episode=2, seed=0, train_mode=False)
    assert "reward %.4f" % rewards[0] in replayed.stdout
    # A file for another network, or with broken statistics, is a one-line error.
    for broken in (dict(best, network=dict(best["network"], hidden=[7])),
                   dict(best, observation_normalization={"mean": [0.0] * 3, "std": [1.0] * 3}),
                   dict(best, observation_normalization={"mean": [0.0] * 15, "std": [0.0] * 15})):
        (tmp_path / "broken.json").write_text(json.dumps(broken))
        refused = replay(HOPPER, tmp_path / "broken.json")
        assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_time_input_flag_names_the_network_in_files_and_model_py_rebuilds_it(tmp_path):
    arguments = ["cartpole_swingup", "-n", "1", "-t", "4", "--generations", "2", "--time_input", "1",
                 "--eval_steps", "1", "--eval_episodes", "2"]
    run_train(arguments, tmp_path)
    name = "cartpole_swingup-time.cma.1.4"
    best = load(tmp_path, name, ".best.json")
    assert best["network"]["time_factor"] == config.TIME_FACTOR
    assert len(best["params"]) == (6 * 10 + 10) + (10 * 1 + 1)  # 5 observations and t/1000 -> 10 -> 1
    replayed = replay("cartpole_swingup", tmp_path / (name + ".best.json"), "--episodes", "1")
    assert replayed.returncode == 0 and "episode 0: reward" in replayed.stdout, replayed.stderr
    # The same parameters read as a network without the time input are refused in one line.
    (tmp_path / "no_time.json").write_text(json.dumps(dict(best, network=dict(best["network"], time_factor=0))))
    refused = replay("cartpole_swingup", tmp_path / "no_time.json")
    assert refused.returncode == 2 and "parameters but" in refused.stderr, refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_hidden_flag_names_the_network_in_files_and_model_py_rebuilds_it(tmp_path):
    arguments = ["cartpole_swingup", "-n", "1", "-t", "4", "--generations", "2", "--hidden", "8,4",
                 "--activation", "relu", "--eval_steps", "1", "--eval_episodes", "2"]
    run_train(arguments, tmp_path)
    name = "cartpole_swingup-h8-4-relu.cma.1.4"
    current = load(tmp_path, name, ".json")
    assert current["network"]["hidden"] == [8, 4] and current["network"]["activation"] == "relu"
    assert len(current["params"]) == (5 * 8 + 8) + (8 * 4 + 4) + (4 * 1 + 1)
    assert current["observation_normalization"] is None
    replayed = replay("cartpole_swingup", tmp_path / (name + ".best.json"))
    assert replayed.returncode == 0 and "episode 0: reward" in replayed.stdout, replayed.stderr
