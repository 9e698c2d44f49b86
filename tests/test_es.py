"""Tests of es.py: every optimizer solves a sphere, restores bit-identically, is seeded, survives
bad fitness, rebuilds candidates by index, moves with set_mu and decays weights."""

import json
import os
import pickle
import subprocess
import sys
import warnings

import numpy as np
import pytest

import es
import plain_state
from conftest import ROOT
import run_files

OPTIMUM = 3.0
NUM_PARAMS = 10


def sphere_fitness(x):
    """Maximum 0 at x = OPTIMUM in every coordinate."""
    return -float(np.sum((np.asarray(x) - OPTIMUM) ** 2))


def population_fitness(solutions):
    return np.array([sphere_fitness(x) for x in solutions])


# Small, fast configurations; every one is a different code path worth covering.
STATE_FACTORIES = {  # pycma's mirrored sampling below a population of 6, and its diagonal covariance
    "cma_tiny": lambda seed=1, **kw: es.CMAES(NUM_PARAMS, sigma_init=1.0, popsize=2, weight_decay=0.0, seed=seed),
    "cma_diagonal": lambda seed=1, **kw: es.CMAES(NUM_PARAMS, sigma_init=1.0, popsize=8, diagonal=True, seed=seed),
}
FACTORIES = {
    "cma": lambda seed=1, **kw: es.CMAES(NUM_PARAMS, sigma_init=1.0, popsize=16, weight_decay=0.0,
                                         seed=seed, **kw),
    "pepg": lambda seed=1, **kw: es.PEPG(NUM_PARAMS, sigma_init=1.0, popsize=33,
                                         average_baseline=False, rank_fitness=False,
                                         learning_rate=0.1, weight_decay=0.0, forget_best=False,
                                         update_rule=es.Adam(NUM_PARAMS, beta1=0.9), seed=seed,
                                         **kw),
    "pepg_top": lambda seed=1, **kw: es.PEPG(NUM_PARAMS, sigma_init=1.0, popsize=32, top_directions=0.25,
                                             learning_rate=0.2, learning_rate_decay=0.98,
                                             learning_rate_limit=1e-4, sigma_decay=0.98, sigma_limit=1e-3,
                                             weight_decay=0.0, forget_best=False, update_rule="clipup",
                                             seed=seed, **kw),
    "ses": lambda seed=1, **kw: es.PEPG(NUM_PARAMS, sigma_init=1.0, popsize=32, elite_ratio=0.2,
                                        sigma_decay=0.98, sigma_limit=1e-6, weight_decay=0.0,
                                        forget_best=False, seed=seed, **kw),
    "openes": lambda seed=1, **kw: es.OpenES(NUM_PARAMS, sigma_init=1.0, popsize=32,
                                             antithetic=True, learning_rate=0.2,
                                             learning_rate_decay=0.98, learning_rate_limit=1e-6,
                                             sigma_decay=0.98, sigma_limit=1e-4,
                                             weight_decay=0.0, forget_best=False, seed=seed,
                                             **kw),
    "openes_plain": lambda seed=1, **kw: es.OpenES(NUM_PARAMS, sigma_init=0.5, popsize=20,
                                                   weight_decay=0.0, seed=seed, **kw),
    "ga": lambda seed=1, **kw: es.SimpleGA(NUM_PARAMS, sigma_init=1.0, popsize=32,
                                           sigma_decay=0.97, sigma_limit=1e-6, weight_decay=0.0,
                                           seed=seed, **kw),
    "snes": lambda seed=1, **kw: es.SNES(NUM_PARAMS, sigma_init=1.0, popsize=16, forget_best=False, seed=seed,
                                         **kw),
}
SOLVING = ["cma", "pepg", "pepg_top", "ses", "openes", "ga", "snes"]


def run_generations(solver, num_generations, fitness_fn=population_fitness):
    for _ in range(num_generations):
        solver.tell(fitness_fn(solver.ask()))
    return solver


@pytest.mark.parametrize("name,tolerance", [("cma", 1e-6), ("pepg", 1e-3), ("pepg_top", 1e-2), ("ses", 1e-3),
                                            ("openes", 1e-2), ("ga", 1e-3), ("snes", 1e-3)])
def test_solves_sphere(name, tolerance):
    solver = run_generations(FACTORIES[name](), 300)
    best_params, best_fitness, generation_best, rms_stdev = solver.result()
    assert np.max(np.abs(best_params - OPTIMUM)) < tolerance
    assert np.max(np.abs(solver.current_param() - OPTIMUM)) < 10 * tolerance
    assert best_fitness >= generation_best
    assert best_fitness == pytest.approx(sphere_fitness(best_params))
    assert np.isfinite(rms_stdev) and rms_stdev > 0


def test_article_loop_runs_unchanged():
    for solver in (es.CMAES(NUM_PARAMS, sigma_init=1.0, popsize=16, seed=0),
                   es.PEPG(NUM_PARAMS, sigma_init=1.0, popsize=32, elite_ratio=0.2, seed=0),
                   es.OpenES(NUM_PARAMS, sigma_init=1.0, popsize=32, learning_rate=0.1, seed=0),
                   es.SimpleGA(NUM_PARAMS, sigma_init=1.0, popsize=32, seed=0)):
        required_fitness = -1.0
        generation = 0
        while True:
            solutions = solver.ask()
            fitness_list = np.zeros(solver.popsize)
            for i in range(solver.popsize):
                fitness_list[i] = sphere_fitness(solutions[i])
            solver.tell(fitness_list)
            result = solver.result()
            if result[1] > required_fitness:
                break
            generation += 1
            assert generation < 2000, f"{type(solver).__name__} did not reach the target"
        assert solutions.shape == (solver.popsize, solver.num_params)
        assert len(result) == 4


def assert_same_future(first, second, num_generations=4):
    for _ in range(num_generations):
        first_solutions, second_solutions = first.ask(), second.ask()
        assert np.array_equal(first_solutions, second_solutions)
        fitness = population_fitness(first_solutions)
        first.tell(fitness)
        second.tell(fitness)
        for a, b in zip(first.result(), second.result()):
            assert np.array_equal(a, b)
        assert np.array_equal(first.current_param(), second.current_param())


def through_a_file(state, tmp_path):
    """`state` written as a checkpoint's data and read back (no pickle: JSON and raw arrays)."""
    path = str(tmp_path / "state.ckpt")
    run_files.write_checkpoint(path, {"optimizer": state}, sync=False)
    return run_files.read_checkpoint(path)["optimizer"]


@pytest.mark.parametrize("name", sorted(FACTORIES) + ["cma_tiny", "cma_diagonal"])
def test_a_state_taken_into_a_twin_continues_bit_identically(name, tmp_path):
    factory = STATE_FACTORIES.get(name) or FACTORIES[name]
    solver = run_generations(factory(), 5)
    snapshot = solver.get_state()
    into_twin = factory(seed=1)
    into_twin.set_state(through_a_file(snapshot, tmp_path))
    into_other_seed = factory(seed=99)  # everything the seed made is in the state
    into_other_seed.set_state(snapshot)
    assert_same_future(solver, into_twin)
    solver.set_state(snapshot)
    assert_same_future(solver, into_other_seed)
    assert not np.array_equal(factory(seed=1).ask(), into_twin.ask())  # the state moved it past a fresh start


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_restore_between_ask_and_tell(name):
    solver = run_generations(FACTORIES[name](), 3)
    solutions = solver.ask()
    twin = FACTORIES[name]()
    twin.set_state(solver.get_state())
    fitness = population_fitness(solutions)
    solver.tell(fitness)
    twin.tell(fitness)
    assert_same_future(solver, twin)


def test_a_state_holds_no_code_and_none_of_pycmas_options():
    solver = run_generations(FACTORIES["cma"](), 2)
    state = solver.get_state()
    text = json.dumps(state, default=lambda value: value.tolist())  # arrays aside, plain JSON
    assert "signals_filename" not in text and "outcmaes" not in text  # pycma's options and its logger's paths

    def strings(node):
        if isinstance(node, str):
            yield node
        elif isinstance(node, dict):
            for key, item in node.items():
                for value in ([value for _, value in item] if key == "dict" else [item]):  # a dict's keys are data
                    yield from strings(value)
        elif isinstance(node, list):
            for item in node:
                yield from strings(item)

    assert set(strings(state["state"])) == {"PCG64"}  # the only text a state holds: its generator's kind
    with pytest.raises(plain_state.StateMismatch):
        FACTORIES["pepg"]().set_state(solver.get_state())
    hostile = solver.get_state()
    hostile["state"]["object"]["ask"] = 1  # shadowing a method is refused, not taken
    with pytest.raises(plain_state.StateMismatch, match="'ask'"):
        FACTORIES["cma"]().set_state(hostile)


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_seeded_reproducibility_and_independence(name):
    first, same_seed, other_seed = (FACTORIES[name](seed=7), FACTORIES[name](seed=7),
                                    FACTORIES[name](seed=8))
    # Interleaved use and reseeding numpy's global state must not couple the replicas.
    run_generations(first, 3)
    np.random.seed(12345)
    run_generations(other_seed, 2)
    run_generations(same_seed, 3)
    assert_same_future(first, same_seed)
    assert not np.array_equal(first.ask(), other_seed.ask())
    # ... and the optimizers never draw from (or reseed) the global state.
    np.random.seed(1)
    run_generations(FACTORIES[name](seed=0), 2)
    assert np.array_equal(np.random.get_state()[1], np.random.RandomState(1).get_state()[1])


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_bad_fitness_ranks_worst_and_state_stays_finite(name):
    solver = run_generations(FACTORIES[name](), 3)
    for bad_value in (np.nan, np.inf, -np.inf):
        solutions = solver.ask()
        fitness = population_fitness(solutions)
        fitness[[int(np.argmax(fitness)), 0]] = bad_value  # the best row turns bad: it must lose
        with pytest.warns(RuntimeWarning, match="NaN or infinite"):
            solver.tell(fitness)
        assert solver.result()[2] == np.max(fitness[np.isfinite(fitness)])
        assert np.isfinite(solver.result()[1])
        assert np.all(np.isfinite(solver.current_param()))
        assert np.isfinite(solver.rms_stdev())
    solver.ask()
    mean_before, stdev_before = solver.current_param(), solver.rms_stdev()
    with pytest.warns(RuntimeWarning, match="left as it was"):
        solver.tell(np.full(solver.popsize, np.nan))
    # Nothing to learn from a generation without one finite fitness: the distribution stays put.
    assert np.array_equal(solver.current_param(), mean_before) and solver.rms_stdev() == stdev_before
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run_generations(solver, 2)
    assert np.all(np.isfinite(solver.ask()))


def test_sanitize_fitness_puts_bad_values_below_the_worst():
    with pytest.warns(RuntimeWarning):
        cleaned, finite = es.sanitize_fitness([1.0, np.nan, -2.0, np.inf, -np.inf], 5)
    assert finite.tolist() == [True, False, True, False, False]
    assert np.all(np.isfinite(cleaned))
    assert np.all(cleaned[~finite] < cleaned[finite].min())
    ranks = es.centered_ranks(cleaned)
    assert ranks[2] == pytest.approx(0.25) and ranks[0] == pytest.approx(0.5)


def test_ga_elites_exclude_bad_rows():
    solver = es.SimpleGA(4, popsize=10, elite_ratio=0.3, seed=0, weight_decay=0.0)
    solutions = solver.ask()
    fitness = np.arange(10.0)
    fitness[[7, 8, 9]] = [np.nan, np.inf, -np.inf]
    with pytest.warns(RuntimeWarning):
        solver.tell(fitness)
    assert np.array_equal(solver.elite_params, solutions[[6, 5, 4]])
    assert solver.result()[1] == 6.0


def test_ga_bad_rows_never_displace_earlier_elites():
    solver = es.SimpleGA(4, popsize=10, elite_ratio=0.3, seed=0, weight_decay=0.0)
    solver.ask()
    solver.tell(np.full(10, -100.0))
    earlier_elites = solver.elite_params.copy()
    solutions = solver.ask()
    with pytest.warns(RuntimeWarning):
        solver.tell(np.array([10.0, 11.0] + [np.nan] * 8))
    assert solver.elite_fitness.tolist() == [11.0, 10.0, -100.0]
    assert np.array_equal(solver.elite_params, np.vstack([solutions[[1, 0]], earlier_elites[:1]]))


def test_centered_ranks_give_ties_their_average_rank():
    assert es.centered_ranks([3.0, 1.0, 1.0]).tolist() == [0.5, -0.25, -0.25]
    assert es.centered_ranks([2.0, 2.0, 2.0, 2.0]).tolist() == [0.0] * 4
    assert es.centered_ranks([0.1, 0.3, 0.2]).tolist() == [-0.5, 0.5, 0.0]


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_candidate_rebuilds_each_row(name):
    solver = run_generations(FACTORIES[name](), 2)
    solutions = solver.ask()
    for index in range(solver.popsize):
        assert np.array_equal(solver.candidate(index), solutions[index])
    with pytest.raises(IndexError):
        solver.candidate(solver.popsize)
    solver.tell(population_fitness(solutions))
    with pytest.raises(RuntimeError):
        solver.candidate(0)


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_the_population_basis_changes_whenever_the_population_does(name):
    """What train.py digests to tell replicas apart: a replica whose population differs in one bit must have
    a different basis, and the basis is never bigger than the population and the mean together."""
    solver = run_generations(FACTORIES[name](), 2)
    twin = pickle.loads(pickle.dumps(solver))
    population = solver.ask()
    basis = solver.population_basis()
    twin.ask()
    assert all(np.array_equal(a, b) for a, b in zip(basis, twin.population_basis()))
    assert sum(np.size(array) for array in basis) <= population.size + 2 * solver.num_params + 1

    def drifted(change):
        replica = pickle.loads(pickle.dumps(solver))
        replica.tell(np.zeros(solver.popsize))  # any fitness; replica and twin stay alike but for the change
        twin_replica = pickle.loads(pickle.dumps(replica))
        change(replica)
        return (replica.ask(), replica.population_basis()), (twin_replica.ask(), twin_replica.population_basis())

    changes = [lambda replica: replica.set_mu(np.nextafter(replica.current_param(), np.inf))]  # one ulp
    if isinstance(getattr(solver, "sigma", None), (float, np.ndarray)):
        changes.append(lambda replica: setattr(replica, "sigma", np.nextafter(replica.sigma, np.inf)))
    for change in changes:
        (population, basis), (twin_population, twin_basis) = drifted(change)
        assert not np.array_equal(population, twin_population)
        assert not all(np.array_equal(a, b) for a, b in zip(basis, twin_basis))
    with pytest.raises(RuntimeError):
        FACTORIES[name]().population_basis()


def test_candidate_for_pepg_average_baseline_and_plain_openes():
    for solver in (es.PEPG(6, popsize=8, seed=3), es.OpenES(6, popsize=7, seed=3),
                   es.PEPG(6, popsize=9, average_baseline=False, seed=3)):
        solutions = solver.ask()
        rebuilt = np.array([solver.candidate(j) for j in range(solver.popsize)])
        assert np.array_equal(rebuilt, solutions)


def test_difference_weights_keep_each_pairs_sign_and_rank_its_size():
    assert list(es.difference_weights([3.0, 1.0, 0.0, 7.0], [1.0, 5.0, 0.0, 5.0])) == [0.5, -1.0, 0.0, 0.5]
    assert list(es.difference_weights([1e9, 1.0], [0.0, 0.0])) == [1.0, 0.0]  # an outlier counts no more than 1
    assert list(es.difference_weights([1.0], [2.0])) == [-1.0]


MIRRORING = {"pepg", "pepg_top", "ses", "openes", "snes"}


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_mirror_row_names_the_first_row_of_each_mirrored_pair_and_a_lone_row_itself(name):
    solver = FACTORIES[name]()
    solver.ask()
    pairs = {}
    for row in range(solver.popsize):
        pairs.setdefault(solver.mirror_row(row), []).append(row)
    mean = solver.current_param()
    for first, rows in pairs.items():
        assert first == rows[0] and len(rows) <= 2
        if len(rows) == 2:  # mean + e and mean - e
            assert np.allclose(solver.candidate(rows[0]) + solver.candidate(rows[1]), 2 * mean)
            assert not np.allclose(solver.candidate(rows[0]), mean)
    lone = [rows[0] for rows in pairs.values() if len(rows) == 1]
    # pepg's factory has no average baseline: its row 0 is the mean itself, mirrored by no row
    assert lone == ([0] if name == "pepg" else [] if name in MIRRORING else list(range(solver.popsize)))
    with pytest.raises(IndexError):
        solver.mirror_row(solver.popsize)


def test_row_streams_match_numpys_own_seeding():
    """The ask seeds all its rows at once; each must start where numpy's SeedSequence([seed, row]) and
    PCG64 start it, for generation seeds of one and two 32-bit words."""
    draw = np.random.default_rng(7)
    seeds = [0, 1, 2**32 - 1, 2**32, 2**64 - 1] + [int(draw.integers(0, 2**64, dtype=np.uint64)) >> shift
                                                   for shift in (0, 20, 40)]
    for seed in seeds:
        streams = es._RowStreams(seed, 40)
        for row in (0, 1, 17, 39):
            assert streams.generator(row).bit_generator.state == np.random.PCG64(np.random.SeedSequence([seed, row])).state
            assert np.array_equal(streams.generator(row).standard_normal(5), es._row_generator(seed, row).standard_normal(5))


def test_generation_seed_changes_each_ask():
    solver = FACTORIES["pepg"]()
    seeds = set()
    for _ in range(3):
        solver.tell(population_fitness(solver.ask()))
        seeds.add(solver.generation_seed)
    assert len(seeds) == 3


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_set_mu_moves_the_distribution(name):
    solver = run_generations(FACTORIES[name](), 2)
    target = np.linspace(-4.0, 4.0, NUM_PARAMS)
    solver.set_mu(target)
    assert np.allclose(solver.current_param(), target)
    population_mean = solver.ask().mean(axis=0)
    assert np.max(np.abs(population_mean - target)) < 2.0
    with pytest.raises(ValueError):
        solver.set_mu(np.zeros(NUM_PARAMS + 1))


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_weight_decay_pulls_towards_zero(name):
    start = np.full(NUM_PARAMS, 2.0)
    solver = FACTORIES[name](x0=start)
    solver.weight_decay = 0.5

    def flat(solutions):
        return np.zeros(len(solutions))

    run_generations(solver, 80, flat)
    assert np.linalg.norm(solver.current_param()) < 0.75 * np.linalg.norm(start)
    penalty = es.weight_decay_penalty(0.5, np.array([[1.0, -1.0], [0.0, 0.0]]))
    assert penalty.tolist() == [0.5, 0.0]


def test_result_and_best_param_before_and_after_tell():
    solver = es.OpenES(3, popsize=4, seed=0, forget_best=False, rank_fitness=False)
    best_params, best_fitness, _, _ = solver.result()
    assert best_fitness == -np.inf and np.array_equal(best_params, np.zeros(3))
    solutions = solver.ask()
    solver.tell([1.0, 5.0, 2.0, 0.0])
    assert np.array_equal(solver.best_param(), solutions[1]) and solver.result()[1] == 5.0
    solver.ask()
    solver.tell([0.0, 0.0, 0.0, 0.0])
    assert solver.result()[1] == 5.0 and solver.result()[2] == 0.0


def test_ask_returns_read_only_population():
    solver = FACTORIES["openes"]()
    solutions = solver.ask()
    with pytest.raises(ValueError):
        solutions[0, 0] = 1.0


def test_cma_wrapper_options(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert es.CMAES(es.CMA_FULL_COVARIANCE_MAX_PARAMS, popsize=8, seed=0).diagonal is False
    large = es.CMAES(es.CMA_FULL_COVARIANCE_MAX_PARAMS + 1, popsize=8, seed=0)
    assert large.diagonal is True and large._es.opts["CMA_diagonal"] is True
    forced = es.CMAES(20, popsize=8, seed=0, diagonal=True)
    run_generations(forced, 3, lambda x: -np.sum(x * x, axis=1))
    assert forced._es.opts["CMA_diagonal"] is True
    assert os.listdir(tmp_path) == []  # pycma wrote no files


def test_cma_maximises():
    solver = es.CMAES(4, sigma_init=0.5, popsize=8, seed=0)
    run_generations(solver, 40, lambda x: np.sum(x, axis=1) - np.sum(x * x, axis=1))
    assert np.allclose(solver.current_param(), 0.5, atol=0.05)  # argmax of x - x^2


@pytest.mark.parametrize("name", es.OPTIMIZER_NAMES)
def test_make_optimizer_presets(name):
    solver = es.make_optimizer(name, num_params=5, popsize=16, seed=0, weight_decay=0.0)
    assert solver.num_params == 5 and solver.popsize == 16 and solver.weight_decay == 0.0
    run_generations(solver, 2)
    expected = {"cma": es.CMAES, "pepg": es.PEPG, "ses": es.PEPG, "openes": es.OpenES,
                "ga": es.SimpleGA, "snes": es.SNES}[name]
    assert type(solver) is expected
    if name == "ses":
        assert solver.elite_popsize > 0
    if name == "openes":
        assert solver.antithetic
    overridden = es.make_optimizer(name, num_params=5, popsize=16, sigma_init=0.3)
    assert overridden.sigma_init == 0.3


@pytest.mark.parametrize("build,message", [
    (lambda: es.OpenES(0), "num_params"),
    (lambda: es.OpenES(3, popsize=1), "popsize"),
    (lambda: es.PEPG(3, sigma_init=0.0), "sigma_init"),
    (lambda: es.CMAES(3, sigma_init=-1.0), "sigma_init"),
    (lambda: es.SimpleGA(3, sigma_init=float("nan")), "sigma_init"),
    (lambda: es.OpenES(3, popsize=5, antithetic=True), "even popsize"),
    (lambda: es.PEPG(3, popsize=5), "even popsize"),
    (lambda: es.PEPG(3, popsize=6, average_baseline=False), "odd popsize"),
    (lambda: es.SimpleGA(3, popsize=5, elite_ratio=0.1), "elite_ratio"),
    (lambda: es.PEPG(3, sigma_max_change=1.5), "sigma_max_change"),
    (lambda: es.PEPG(3, top_directions=0.0), "top_directions"),
    (lambda: es.PEPG(3, top_directions=1.5), "top_directions"),
    (lambda: es.OpenES(3, weight_decay=-0.1), "weight_decay"),
    (lambda: es.OpenES(3, x0=[1.0, 2.0]), "x0"),
    (lambda: es.OpenES(3, update_rule="rmsprop"), "update_rule"),
    (lambda: es.make_optimizer("nes", 3, 8), "unknown optimizer"),
    (lambda: es.SNES(3, popsize=5), "even popsize"),
])
def test_invalid_arguments_raise_value_error(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_tell_checks_its_input():
    solver = es.OpenES(3, popsize=4, seed=0)
    with pytest.raises(RuntimeError, match="ask"):
        solver.tell(np.zeros(4))
    solver.ask()
    with pytest.raises(ValueError, match="4 fitness values"):
        solver.tell(np.zeros(3))
    with pytest.raises(ValueError, match="for 'OpenES', not for a PEPG"):
        es.PEPG(3, popsize=4).set_state(solver.get_state())


def test_pepg_top_directions_step_the_mean_along_the_best_pairs_only():
    """4 mirrored pairs, top_directions 0.5: the step is SGD's along pairs 1 and 2 (best sides 8
    and 7), from the ranks of all 8 rows; sigma's update is the one of all pairs."""
    fitness = np.array([1.0, 8.0, 2.0, 3.0, 4.0, 5.0, 7.0, 6.0])  # pair k is rows k and 4 + k

    def told(top_directions):
        solver = es.PEPG(3, sigma_init=0.5, popsize=8, learning_rate=0.1, weight_decay=0.0, update_rule="sgd",
                         top_directions=top_directions, seed=5)
        solutions = solver.ask()
        start = solver.current_param().copy()
        solver.tell(fitness)
        return solver, solutions, start

    solver, solutions, start = told(0.5)
    epsilon = (solutions[:4] - solutions[4:]) / 2
    ranks = es.centered_ranks(fitness)
    gradient = ((ranks[1] - ranks[5]) * epsilon[1] + (ranks[2] - ranks[6]) * epsilon[2]) / (2 * 2)
    np.testing.assert_allclose(solver.current_param() - start, 0.1 * (1 - 0.9) * gradient, rtol=1e-12)
    every_pair, _, _ = told(1.0)
    assert not np.allclose(every_pair.current_param(), solver.current_param())
    np.testing.assert_array_equal(every_pair.sigma, solver.sigma)
    assert solver.top_pairs == 2 and es.PEPG(3, popsize=8, top_directions=0.01).top_pairs == 1


def test_a_pepg_pickled_before_top_directions_existed_follows_every_pair():
    solver, older = es.PEPG(4, popsize=8, seed=3), es.PEPG(4, popsize=8, seed=3)
    del older.top_directions  # as a checkpoint of the code before the option unpickles
    older = pickle.loads(pickle.dumps(older))
    fitness = np.arange(8.0)[::-1]
    for optimizer in (solver, older):
        optimizer.ask()
        optimizer.tell(fitness)
    np.testing.assert_array_equal(older.current_param(), solver.current_param())
    assert "top_directions" not in vars(older) and older.top_pairs == 4


@pytest.mark.parametrize("name", es.OPTIMIZER_NAMES)
def test_step_scale_lengthens_every_step_length_setting_given_or_preset_and_nothing_else(name):
    plain = es.make_optimizer(name, 6, 20, sigma_init=0.2, seed=3)
    scaled = es.make_optimizer(name, 6, 20, sigma_init=0.2, seed=3, step_scale=2.5)
    lengths = ["sigma_init"] + [key for key in es.STEP_LENGTH_SETTINGS if key in es.OPTIMIZERS[name].presets]
    for key in lengths:
        assert getattr(scaled, key) == pytest.approx(2.5 * getattr(plain, key)), key
    others = {key: value for key, value in vars(plain).items()  # the current sigma starts at sigma_init
              if key not in lengths + ["sigma"] and isinstance(value, (int, float, bool, str))}
    assert others == {key: vars(scaled)[key] for key in others}
    if name == "pepg":  # a rate given, not preset, is lengthened too
        given = es.make_optimizer(name, 6, 8, step_scale=2.5, learning_rate=0.04)
        assert (given.learning_rate, given.sigma_limit) == (pytest.approx(0.1), pytest.approx(0.05))


def test_cma_es_starts_without_loading_matplotlib_and_leaves_it_importable():
    """pycma loads matplotlib's pyplot at import for plots the optimizer never draws (about 1 s a rank): es imports
    it without, and a later import of matplotlib in the same process works as ever."""
    script = ("import sys, warnings; warnings.simplefilter('error'); import es; es.CMAES(4, popsize=6).ask(); "
              "print('matplotlib' in sys.modules); import matplotlib.pyplot; print('matplotlib.pyplot' in sys.modules)")
    completed = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.split() == ["False", "True"], completed.stdout + completed.stderr
