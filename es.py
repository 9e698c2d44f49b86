"""Evolution strategies behind one ask/tell interface: CMA-ES, PEPG, OpenAI-ES, a simple GA, SNES.

Every optimizer MAXIMISES fitness and is used the same way::

    solver = es.PEPG(num_params, popsize=101, average_baseline=False, seed=1)
    while True:
        solutions = solver.ask()                      # (popsize, num_params), read-only
        fitness_list = np.zeros(solver.popsize)
        for i in range(solver.popsize):
            fitness_list[i] = evaluate(solutions[i])
        solver.tell(fitness_list)
        result = solver.result()   # (best_params, best_fitness, generation_best_fitness, rms_stdev)
        if result[1] > MY_REQUIRED_FITNESS:
            break

Common surface: ``num_params``, ``popsize``, ``generation``, ``ask()``, ``tell(fitness)``,
``result()``, ``current_param()`` (the distribution mean; the best elite for the GA),
``best_param()``, ``set_mu(params)``, ``rms_stdev()``, ``candidate(j)``, ``population_basis()``, ``generation_seed``,
``get_state()`` / ``set_state(state)``.
``get_state()`` is the optimizer's whole state as plain data (numbers, arrays, lists: no class,
function or string of its own); ``set_state`` takes it into an optimizer built with the same
arguments, which then continues bit-identically (pycma's inside CMAES included). So a state read
from a file can change numbers, never code, and the options stay the constructor's.

Determinism (for replicas on MPI ranks): all randomness comes from one private
``numpy.random.Generator`` per optimizer, seeded by ``seed``; the global numpy state is
never read or written.  ``ask()`` is a deterministic function of the optimizer state, so
replicas built from the same arguments (or the same state) that are told the same fitness
vectors stay bit-identical.  For PEPG, OpenES and SimpleGA each ``ask()`` draws a 64-bit
``generation_seed`` and the random numbers of row j (or antithetic pair j) come from
``numpy.random.SeedSequence([generation_seed, j])`` (SNES likewise), so ``candidate(j)`` rebuilds one row
from the distribution state without computing the others.  CMA-ES samples through pycma
(its mirrored / TPA-injected rows cannot be rebuilt one by one), so there every replica
runs pycma's ask and ``candidate(j)`` returns the row cached by the last ``ask()``.

Bad fitness values (NaN, +inf, -inf) are ranked below the worst finite value, with a
``RuntimeWarning``; they never reach the distribution state and never become the best.

Weight decay everywhere means ``adjusted = fitness - weight_decay * mean(x**2)`` (it pulls
parameters towards zero).  PEPG and OpenES with ``rank_fitness`` apply it to the centred
ranks, as estool does, so there the coefficient is on the rank scale [-0.5, 0.5].
"""

import copy
import dataclasses
import math
import operator
import sys
import types
import typing
import warnings

import numpy as np

import plain_state

# Full covariance costs O(n^2) memory and about 0.25 s per generation at n=1000, popsize 256
# on this machine (0.9 s at n=2000); above this size CMAES defaults to a diagonal covariance.
CMA_FULL_COVARIANCE_MAX_PARAMS = 1000

# Lower bound for PEPG's per-parameter sigma, so its log-likelihood terms stay finite.
SIGMA_FLOOR = 1e-12

STATE_FORMAT_VERSION = 2  # 1 was a deep copy of the attributes, for pickling


# ---------------------------------------------------------------- shared pieces

def centered_ranks(fitness):
    """Ranks mapped linearly onto [-0.5, 0.5] (worst -> -0.5, best -> 0.5).

    Equal values share their average rank, so ties (the stand-ins for NaN rows among them)
    carry no invented order.
    """
    fitness = np.asarray(fitness, dtype=np.float64)
    order = np.argsort(fitness, kind="stable")
    group_starts = np.flatnonzero(np.r_[True, np.diff(fitness[order]) != 0])
    group_ends = np.r_[group_starts[1:], fitness.size]
    ranks = np.empty(fitness.size, dtype=np.float64)
    ranks[order] = np.repeat((group_starts + group_ends - 1) / 2.0, group_ends - group_starts)
    return ranks / (fitness.size - 1) - 0.5


def difference_weights(plus, minus):
    """One weight per mirrored pair: the sign of its difference, times the rank of the difference's size among the
    pairs mapped onto [0, 1] (the smallest 0, the largest 1; equal sizes share their rank). Unlike ranks over the
    whole population it does not mix in how good both sides are, and one outlier pair counts no more than 1."""
    differences = np.asarray(plus, dtype=np.float64) - np.asarray(minus, dtype=np.float64)
    sizes = centered_ranks(np.abs(differences)) + 0.5 if differences.size > 1 else np.ones(differences.size)
    return np.sign(differences) * sizes


def weight_decay_penalty(weight_decay, solutions):
    """Per-row L2 penalty ``weight_decay * mean(x**2)``; subtract it from fitness."""
    solutions = np.asarray(solutions, dtype=np.float64)
    return weight_decay * np.mean(solutions * solutions, axis=1)


def sanitize_fitness(fitness, popsize):
    """Return (finite copy of fitness, mask of the originally finite rows).

    Non-finite values are replaced by a value below every finite one, with a warning.
    """
    values = np.array(fitness, dtype=np.float64).reshape(-1)
    if values.size != popsize:
        raise ValueError(f"tell() expects {popsize} fitness values, got {values.size}")
    finite = np.isfinite(values)
    if finite.all():
        return values, finite
    bad_rows = np.flatnonzero(~finite)
    if finite.any():
        warnings.warn(
            f"{bad_rows.size} of {popsize} fitness values are NaN or infinite "
            f"(rows {bad_rows[:8].tolist()}{'...' if bad_rows.size > 8 else ''}); "
            "they are ranked as the worst", RuntimeWarning, stacklevel=3)
    else:
        warnings.warn(f"all {popsize} fitness values are NaN or infinite: the distribution is "
                      "left as it was", RuntimeWarning, stacklevel=3)
    if finite.any():
        lowest, highest = values[finite].min(), values[finite].max()
        gap = highest - lowest if highest > lowest else max(abs(lowest), 1.0)
        worst = max(lowest - gap, -np.finfo(np.float64).max)
    else:
        worst = 0.0  # nothing to learn from: every row looks the same
    values[~finite] = worst
    return values, finite


class Adam:
    """Adam ascent step (estool's betas: 0.99, 0.999); ``step`` returns the change to add."""

    def __init__(self, num_params, beta1=0.99, beta2=0.999, epsilon=1e-8):
        self.beta1, self.beta2, self.epsilon = beta1, beta2, epsilon
        self.first_moment = np.zeros(num_params)
        self.second_moment = np.zeros(num_params)
        self.step_count = 0

    def step(self, gradient, learning_rate):
        self.step_count += 1
        self.first_moment = self.beta1 * self.first_moment + (1.0 - self.beta1) * gradient
        self.second_moment = (self.beta2 * self.second_moment
                              + (1.0 - self.beta2) * gradient * gradient)
        bias_corrected_rate = (learning_rate * math.sqrt(1.0 - self.beta2 ** self.step_count)
                               / (1.0 - self.beta1 ** self.step_count))
        denominator = np.sqrt(self.second_moment) + self.epsilon
        return bias_corrected_rate * self.first_moment / denominator


class SGD:
    """Momentum SGD ascent step; ``step`` returns the change to add."""

    def __init__(self, num_params, momentum=0.9):
        self.momentum = momentum
        self.velocity = np.zeros(num_params)

    def step(self, gradient, learning_rate):
        self.velocity = self.momentum * self.velocity + (1.0 - self.momentum) * gradient
        return learning_rate * self.velocity


class ClipUp:
    """ClipUp (Toklu et al. 2020): momentum over the unit-length gradient, the velocity's norm
    clipped to ``max_speed`` (twice the learning rate unless given), so one noisy generation
    can never throw the mean far; ``step`` returns the change to add."""

    def __init__(self, num_params, momentum=0.9, max_speed=None):
        self.momentum = momentum
        self.max_speed = None if max_speed is None else _require_real("max_speed", max_speed, low=0.0,
                                                                      low_open=True)
        self.velocity = np.zeros(num_params)

    def step(self, gradient, learning_rate):
        norm = float(np.linalg.norm(gradient))
        if norm > 0:
            self.velocity = self.momentum * self.velocity + (learning_rate / norm) * gradient
        max_speed = 2.0 * learning_rate if self.max_speed is None else self.max_speed
        speed = float(np.linalg.norm(self.velocity))
        if speed > max_speed:
            self.velocity = self.velocity * (max_speed / speed)
        return self.velocity


UPDATE_RULES = {"adam": Adam, "sgd": SGD, "clipup": ClipUp}
# The options a step rule named in UPDATE_RULES takes (PEPG's and OpenES's momentum and max_speed), and which take them.
STEP_RULE_OPTIONS = types.MappingProxyType({"momentum": ("sgd", "clipup"), "max_speed": ("clipup",)})


def _make_step_rule(rule, num_params, momentum=None, max_speed=None):
    """A name of UPDATE_RULES (Adam with estool's betas, SGD and ClipUp with momentum 0.9 unless ``momentum`` is
    given, ClipUp's max speed twice the learning rate unless ``max_speed`` is), or an object with
    ``step(gradient, lr)``."""
    options = {name: value for name, value in (("momentum", momentum), ("max_speed", max_speed)) if value is not None}
    for name in options:
        if rule not in STEP_RULE_OPTIONS[name]:
            raise ValueError(f"{name} is an option of the update rule {' and '.join(STEP_RULE_OPTIONS[name])}, "
                             f"not of {rule!r}")
    if "momentum" in options:
        options["momentum"] = _require_real("momentum", momentum, 0.0, 1.0, high_open=True)
    if isinstance(rule, str) and rule in UPDATE_RULES:
        return UPDATE_RULES[rule](num_params, **options)
    if isinstance(rule, str) or not callable(getattr(rule, "step", None)):
        raise ValueError(f"update_rule must be one of {', '.join(UPDATE_RULES)} or a step rule instance, "
                         f"got {rule!r}")
    return copy.deepcopy(rule)


def _row_generator(generation_seed, row):
    """The random stream of one row (or antithetic pair) of one generation."""
    return np.random.default_rng(np.random.SeedSequence([generation_seed, row]))


# numpy's SeedSequence hashing (M. O'Neill's seed_seq design, pool of 4 words) and PCG64's seeding from
# it, with the constants of numpy/random/bit_generator.pyx and pcg64.h.
_MASK32, _MASK128 = 0xFFFFFFFF, (1 << 128) - 1
_HASH_INIT_A, _HASH_MULT_A, _HASH_INIT_B, _HASH_MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_MULT_L, _MIX_MULT_R = 0xCA01F9DD, 0x4973F715
_SEED_POOL_WORDS = 4
_PCG64_MULTIPLIER = 0x2360ED051FC65DA44385DF649FCCF645


def _uint32_words(value):
    """A non-negative int as SeedSequence reads it: 32-bit words, least significant first, at least one."""
    words = [value & _MASK32]
    value >>= 32
    while value:
        words.append(value & _MASK32)
        value >>= 32
    return words


def _pcg64_row_states(generation_seed, num_rows):
    """(state, inc) of ``PCG64(SeedSequence([generation_seed, row]))`` for rows 0..num_rows-1: the hashing
    done on arrays across the rows (its constants never depend on the data), so the seeding costs about a
    microsecond a row instead of the 10 of building each SeedSequence and bit generator. tests/test_es.py
    checks it against numpy's own, and every candidate(j) rebuilds its row through numpy's."""
    shifts = np.uint32(16)
    hash_constant = _HASH_INIT_A

    def hash_mix(words):
        nonlocal hash_constant
        words = words ^ np.uint32(hash_constant)
        hash_constant = (hash_constant * _HASH_MULT_A) & _MASK32
        words = words * np.uint32(hash_constant)
        return words ^ (words >> shifts)

    def mix(x, y):
        mixed = x * np.uint32(_MIX_MULT_L) - y * np.uint32(_MIX_MULT_R)
        return mixed ^ (mixed >> shifts)

    rows = np.arange(num_rows, dtype=np.uint32)
    entropy = [np.full(num_rows, word, dtype=np.uint32) for word in _uint32_words(generation_seed)] + [rows]
    if len(entropy) > _SEED_POOL_WORDS:
        raise ValueError("generation_seed must be below 2**96")
    zeros = np.zeros(num_rows, dtype=np.uint32)
    pool = [hash_mix(entropy[i] if i < len(entropy) else zeros) for i in range(_SEED_POOL_WORDS)]
    for source in range(_SEED_POOL_WORDS):
        for target in range(_SEED_POOL_WORDS):
            if source != target:
                pool[target] = mix(pool[target], hash_mix(pool[source]))
    # generate_state(4, np.uint64): 8 words from the pool in turn, paired little-endian into 4 uint64s.
    hash_constant = _HASH_INIT_B
    words = []
    for i in range(8):
        word = pool[i % _SEED_POOL_WORDS] ^ np.uint32(hash_constant)
        hash_constant = (hash_constant * _HASH_MULT_B) & _MASK32
        word = word * np.uint32(hash_constant)
        words.append((word ^ (word >> shifts)).astype(np.uint64))
    seed_high, seed_low, sequence_high, sequence_low = (
        (words[2 * k] | (words[2 * k + 1] << np.uint64(32))).tolist() for k in range(4))
    states = []
    for state_high, state_low, increment_high, increment_low in zip(seed_high, seed_low, sequence_high, sequence_low):
        # pcg64_set_seed: inc = 2 * initseq + 1; state = (inc + initstate) * multiplier + inc, modulo 2**128
        increment = (((increment_high << 64) | increment_low) << 1 | 1) & _MASK128
        state = ((((increment + ((state_high << 64) | state_low)) & _MASK128) * _PCG64_MULTIPLIER + increment)
                 & _MASK128)
        states.append((state, increment))
    return states


class _RowStreams:
    """The stream of each row of one generation, as _row_generator gives it, for many rows at once:
    one Generator whose PCG64 is set to the row's seeded state (``generator(row)``, valid until the next
    call). 128 rows of 641 normals take about 10 microseconds a row this way against 17, most of it then
    drawing the normals; every rank asks every generation."""

    def __init__(self, generation_seed, num_rows):
        self._states = _pcg64_row_states(generation_seed, num_rows)
        self._bit_generator = np.random.PCG64(0)
        self._generator = np.random.Generator(self._bit_generator)

    def generator(self, row):
        state, increment = self._states[row]
        self._bit_generator.state = {"bit_generator": "PCG64", "state": {"state": state, "inc": increment},
                                     "has_uint32": 0, "uinteger": 0}
        return self._generator


def _standard_normal_rows(generation_seed, num_rows, num_params, antithetic=False):
    """Row r from row r's own stream, so any row can be rebuilt alone; `antithetic`: then the same rows
    negated, below them."""
    noise = np.empty((2 * num_rows if antithetic else num_rows, num_params))
    streams = _RowStreams(generation_seed, num_rows)
    for row in range(num_rows):
        streams.generator(row).standard_normal(out=noise[row])
    if antithetic:
        np.negative(noise[:num_rows], out=noise[num_rows:])
    return noise


# ---------------------------------------------------------------- argument checks

def _require_int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _require_real(name, value, low=None, high=None, low_open=False, high_open=False):
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if low is not None and (value < low or (low_open and value == low)):
        raise ValueError(f"{name} must be {'>' if low_open else '>='} {low}, got {value}")
    if high is not None and (value > high or (high_open and value == high)):
        raise ValueError(f"{name} must be {'<' if high_open else '<='} {high}, got {value}")
    return value


def _initial_mean(x0, num_params):
    if x0 is None:
        return np.zeros(num_params)
    return _as_param_vector("x0", x0, num_params)


def _initial_sigma(sigma_init, sigma_scale, num_params):
    """One starting sigma per parameter: sigma_init, times sigma_scale's multiplier for that parameter if given
    (each finite and > 0; a network's hidden layers may search narrower than its output layer)."""
    if sigma_scale is None:
        return np.full(num_params, sigma_init)
    scale = _as_param_vector("sigma_scale", sigma_scale, num_params)
    if not np.all(scale > 0):
        raise ValueError("sigma_scale must be > 0 for every parameter")
    return sigma_init * scale


def _as_param_vector(name, params, num_params):
    vector = np.array(params, dtype=np.float64).reshape(-1)
    if vector.size != num_params:
        raise ValueError(f"{name} must have {num_params} values, got {vector.size}")
    if not np.all(np.isfinite(vector)):
        raise ValueError(f"{name} must be finite")
    return vector


def _resolve_seed(seed):
    """An int seed as given, or fresh OS entropy recorded as an int (so a run can be redone)."""
    if seed is None:
        return int(np.random.SeedSequence().entropy)
    return _require_int("seed", seed, 0)


# ---------------------------------------------------------------- base class

class EvolutionStrategy:
    """Shared ask/tell bookkeeping: seeding, fitness checks, best tracking, state."""

    def __init__(self, num_params, popsize, seed, weight_decay, forget_best, x0):
        self.num_params = _require_int("num_params", num_params, 1)
        self.popsize = _require_int("popsize", popsize, 2)
        self.weight_decay = _require_real("weight_decay", weight_decay, low=0.0)
        self.forget_best = bool(forget_best)
        self.seed = _resolve_seed(seed)
        self.generation = 0  # number of completed tell() calls
        self.generation_seed = None
        self._rng = np.random.default_rng(np.random.SeedSequence(self.seed))
        self._solutions = None  # population of the pending ask(), None after tell()
        self._noise = None
        self.best_fitness = -math.inf
        self.current_best_fitness = -math.inf
        self._best_params = _initial_mean(x0, self.num_params)

    # -- the ask/tell loop

    def ask(self):
        """Sample a new population, shape (popsize, num_params), read-only."""
        self.generation_seed = int(self._rng.integers(0, 2 ** 64, dtype=np.uint64))
        solutions, self._noise = self._sample(self.generation_seed)
        solutions.setflags(write=False)
        self._solutions = solutions
        return solutions

    def tell(self, fitness):
        """Update the distribution from the fitness of every row of the last ask()."""
        if self._solutions is None:
            raise RuntimeError("tell() needs a population: call ask() first")
        fitness, finite = sanitize_fitness(fitness, self.popsize)
        self._record_best(fitness, finite)
        if finite.any():  # else nothing to learn from (sanitize_fitness warned)
            self._update(fitness, finite)
        self.generation += 1
        self._solutions = None
        self._noise = None

    def candidate(self, index):
        """Row ``index`` of the last ask(), rebuilt from the state and ``generation_seed``."""
        if self._solutions is None:
            raise RuntimeError("candidate() needs a pending generation: call ask() first")
        index = operator.index(index)
        if not 0 <= index < self.popsize:
            raise IndexError(f"candidate index {index} outside 0..{self.popsize - 1}")
        return self._rebuild(index)

    def mirror_row(self, index):
        """The first row of the mirrored pair row ``index`` is in (the rows mean + e and mean - e of one noise
        vector); ``index`` itself for a row without a mirror. The construction's arguments fix it: no state."""
        index = operator.index(index)
        if not 0 <= index < self.popsize:
            raise IndexError(f"row index {index} outside 0..{self.popsize - 1}")
        return self._mirror_row(index)

    def population_basis(self):
        """Arrays the pending population is computed from, element by element (exactly rounded operations,
        so equal arrays give the same population on any machine): a digest of them tells two replicas'
        populations apart, reading less than the population itself where its rows are mirrored."""
        if self._solutions is None:
            raise RuntimeError("population_basis() needs a pending generation: call ask() first")
        return self._basis()

    def result(self):
        """(best_params, best_fitness, current_generation_best_fitness, rms_stdev), like estool."""
        return (self.best_param(), self.best_fitness, self.current_best_fitness, self.rms_stdev())

    def best_param(self):
        """Best sample seen (raw fitness), or of the last generation when forget_best."""
        return self._best_params.copy()

    def set_mu(self, params):
        """Move the search distribution's centre to ``params``; discards a pending ask()."""
        self._set_center(_as_param_vector("params", params, self.num_params))
        self._solutions = None
        self._noise = None

    # -- state

    def get_state(self):
        """The complete state as plain data (plain_state's tree: numbers and copies of arrays)."""
        return {"optimizer": type(self).__name__, "format": STATE_FORMAT_VERSION,
                "state": plain_state.capture(self, self._settings_objects())}

    def set_state(self, state):
        """Take a ``get_state()`` of an optimizer of this class built with the same arguments; ValueError
        (plain_state.StateMismatch) if it is not one. What it does not hold stays this optimizer's."""
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT_VERSION:
            raise plain_state.StateMismatch("unsupported optimizer state format %r" % (
                state.get("format") if isinstance(state, dict) else None,))
        if state.get("optimizer") != type(self).__name__:
            raise plain_state.StateMismatch("the state is for %r, not for a %s" % (
                state.get("optimizer"), type(self).__name__))
        plain_state.graft(self, state.get("state"), self._settings_objects())

    def _settings_objects(self):
        """What the constructor's arguments made and a state never replaces (CMAES: pycma's options)."""
        return ()

    # -- helpers for subclasses

    def _record_best(self, fitness, finite):
        if not finite.any():
            self.current_best_fitness = -math.inf
            return
        best_row = int(np.argmax(np.where(finite, fitness, -np.inf)))
        self.current_best_fitness = float(fitness[best_row])
        if self.forget_best or self.current_best_fitness > self.best_fitness:
            self.best_fitness = self.current_best_fitness
            self._best_params = np.array(self._solutions[best_row])

    def _init_sigma_schedule(self, sigma_init, sigma_decay, sigma_limit):
        """Check and keep the start sigma and its decay factor and floor (PEPG, OpenES, GA)."""
        self.sigma_init = _require_real("sigma_init", sigma_init, low=0.0, low_open=True)
        self.sigma_decay = _require_real("sigma_decay", sigma_decay, 0.0, 1.0, low_open=True)
        self.sigma_limit = _require_real("sigma_limit", sigma_limit, low=0.0)

    def _penalised(self, fitness):
        if self.weight_decay > 0:
            return fitness - weight_decay_penalty(self.weight_decay, self._solutions)
        return fitness

    def _shaped(self, fitness):
        """Rank-shaped (if rank_fitness) and then weight-decayed fitness, as estool."""
        if self.rank_fitness:
            fitness = centered_ranks(fitness)
        return self._penalised(fitness)

    def current_param(self):
        raise NotImplementedError

    def rms_stdev(self):
        raise NotImplementedError

    def _sample(self, generation_seed):
        raise NotImplementedError

    def _basis(self):
        return (self._solutions,)

    def _rebuild(self, index):
        raise NotImplementedError

    def _mirror_row(self, index):
        return index  # no mirrors (CMA-ES: pycma mirrors only populations below 6, and then not row by row)

    def _update(self, fitness, finite):
        """Move the distribution. ``fitness`` is finite throughout: rows outside the ``finite``
        mask hold a stand-in below every finite value."""
        raise NotImplementedError

    def _set_center(self, params):
        raise NotImplementedError


# ---------------------------------------------------------------- CMA-ES (pycma wrapper)

class _GeneratorNormal:
    """pycma's ``randn(rows, cols)`` option, drawing from a private numpy Generator."""

    def __init__(self, generator):
        self.generator = generator

    def __call__(self, rows, cols):
        return self.generator.standard_normal((rows, cols))


def _import_pycma():
    """pycma, imported without the matplotlib it loads at import for its plots, which no optimizer here draws:
    about 1 s on every rank that starts CMA-ES (docs/results.md). In a process that has matplotlib already, as it is."""
    if "cma" in sys.modules or "matplotlib" in sys.modules:
        import cma
        return cma
    sys.modules["matplotlib"] = None  # pycma's `from matplotlib import pyplot` raises ImportError, which it expects
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its note that plotting is unavailable
            import cma
    finally:
        del sys.modules["matplotlib"]
    return cma


class CMAES(EvolutionStrategy):
    """CMA-ES through pycma (``cma`` package), maximising fitness.

    diagonal: None chooses full covariance for num_params <= CMA_FULL_COVARIANCE_MAX_PARAMS
        (1000) and pycma's ``CMA_diagonal=True`` above; True/False forces it.
    cma_options: extra pycma options, applied last (e.g. ``{'CMA_diagonal': 100}`` for 100
        diagonal iterations first, or a limited-memory ``CMA_sampler``).
    pycma is kept silent and writes no files; its noise comes from this optimizer's Generator.
    """

    def __init__(self, num_params, sigma_init=0.10, popsize=256, weight_decay=0.01, seed=None,
                 x0=None, diagonal=None, forget_best=False, cma_options=None):
        cma = _import_pycma()  # imported here so the other optimizers work without pycma

        super().__init__(num_params, popsize, seed, weight_decay, forget_best, x0)
        self.sigma_init = _require_real("sigma_init", sigma_init, low=0.0, low_open=True)
        if diagonal is None:
            diagonal = self.num_params > CMA_FULL_COVARIANCE_MAX_PARAMS
        self.diagonal = bool(diagonal)
        options = {
            "popsize": self.popsize,
            "CMA_diagonal": self.diagonal,
            "randn": _GeneratorNormal(self._rng),
            "seed": np.nan,             # NaN: pycma leaves numpy's global seed alone
            "verbose": -9,
            "verb_disp": 0,
            "verb_log": 0,
            "signals_filename": "",     # pycma would otherwise poll ./cma_signals.in
        }
        options.update(cma_options or {})
        self._es = cma.CMAEvolutionStrategy(_initial_mean(x0, self.num_params),
                                            self.sigma_init, options)

    def _settings_objects(self):
        # pycma's options (paths, strings it evaluates, callables), its input arguments, its logger (file
        # names) and its wall clock: made from the settings, or no part of the search.
        es = self._es
        return tuple(part for part in (es.opts, getattr(es, "inopts", None), getattr(es, "inputargs", None),
                                       getattr(es, "logger", None), getattr(es, "timer", None)) if part is not None)

    def set_state(self, state):
        super().set_state(state)
        if not hasattr(self._es, "timer"):  # pycma makes it at its first ask; a resumed one needs its own
            import cma.utilities.utils

            self._es.timer = cma.utilities.utils.ElapsedWCTime()

    def ask(self):
        """Sample popsize rows through pycma (read-only array)."""
        solutions = np.array(self._es.ask(), dtype=np.float64)
        solutions.setflags(write=False)
        self._solutions = solutions
        return solutions

    def _rebuild(self, index):
        return self._solutions[index].copy()

    def _update(self, fitness, finite):
        adjusted = self._penalised(fitness)
        self._es.tell(list(self._solutions), (-adjusted).tolist())  # pycma minimises

    def current_param(self):
        """The distribution mean."""
        return np.array(self._es.mean, dtype=np.float64)

    def _set_center(self, params):
        self._es.mean = params.copy()

    def rms_stdev(self):
        """Root mean square of the per-coordinate standard deviations."""
        stds = np.asarray(self._es.result.stds, dtype=np.float64)
        return float(np.sqrt(np.mean(stds * stds)))


# ---------------------------------------------------------------- mean + gradient step

class MeanCentredStrategy(EvolutionStrategy):
    """Base of PEPG and OpenES: samples around a mean ``mu`` that a step rule (Adam or SGD)
    moves along a fitness-gradient estimate, with a decaying learning rate."""

    def __init__(self, num_params, popsize, seed, weight_decay, forget_best, x0, learning_rate,
                 learning_rate_decay, learning_rate_limit, rank_fitness, update_rule, momentum=None, max_speed=None):
        super().__init__(num_params, popsize, seed, weight_decay, forget_best, x0)
        self.learning_rate = _require_real("learning_rate", learning_rate, low=0.0, low_open=True)
        self.learning_rate_decay = _require_real("learning_rate_decay", learning_rate_decay,
                                                 0.0, 1.0, low_open=True)
        self.learning_rate_limit = _require_real("learning_rate_limit", learning_rate_limit,
                                                 low=0.0)
        self.rank_fitness = bool(rank_fitness)
        self.mu = _initial_mean(x0, self.num_params)
        self._step_rule = _make_step_rule(update_rule, self.num_params, momentum, max_speed)

    def current_param(self):
        """The distribution mean."""
        return self.mu.copy()

    def _set_center(self, params):
        self.mu = params.copy()

    def _step_mean(self, gradient):
        self.mu = self.mu + self._step_rule.step(gradient, self.learning_rate)

    def _decay_learning_rate(self):
        if self.learning_rate > self.learning_rate_limit:
            self.learning_rate *= self.learning_rate_decay


# ---------------------------------------------------------------- OpenAI-ES

class OpenES(MeanCentredStrategy):
    """OpenAI-ES (Salimans et al. 2017): isotropic Gaussian of fixed or decaying sigma, mean
    moved by Adam (or SGD) along the normalised-fitness gradient estimate.

    Defaults are estool's class defaults; ``make_optimizer('openes', ...)`` uses its train.py
    values.  antithetic=True needs an even popsize (row k and row k + popsize/2 mirror).
    """

    def __init__(self, num_params, sigma_init=0.10, sigma_decay=0.999, sigma_limit=0.01,
                 learning_rate=0.01, learning_rate_decay=0.9999, learning_rate_limit=0.001,
                 popsize=256, antithetic=False, weight_decay=0.01, rank_fitness=True,
                 forget_best=True, seed=None, x0=None, update_rule="adam", momentum=None, max_speed=None):
        super().__init__(num_params, popsize, seed, weight_decay, forget_best, x0, learning_rate,
                         learning_rate_decay, learning_rate_limit, rank_fitness, update_rule, momentum, max_speed)
        self._init_sigma_schedule(sigma_init, sigma_decay, sigma_limit)
        self.sigma = self.sigma_init
        self.antithetic = bool(antithetic)
        if self.antithetic and self.popsize % 2:
            raise ValueError(f"antithetic sampling needs an even popsize, got {self.popsize}")

    def _num_streams(self):
        return self.popsize // 2 if self.antithetic else self.popsize

    def _sample(self, generation_seed):
        noise = _standard_normal_rows(generation_seed, self._num_streams(), self.num_params, self.antithetic)
        solutions = self.sigma * noise
        solutions += self.mu  # mu + sigma * noise, with one array fewer made (every rank asks every generation)
        return solutions, noise

    def _basis(self):
        return self.mu, np.array([self.sigma]), self._noise[:self._num_streams()]  # the mirrored rows negate these

    def _mirror_row(self, index):
        return index % self._num_streams()

    def _rebuild(self, index):
        stream = index % self._num_streams()
        noise = _row_generator(self.generation_seed, stream).standard_normal(self.num_params)
        if index != stream:
            noise = -noise
        return self.mu + self.sigma * noise

    def _update(self, fitness, finite):
        shaped = self._shaped(fitness)
        spread = shaped.std()
        if spread > 0:  # all-equal fitness carries no direction
            normalised = (shaped - shaped.mean()) / spread
            self._step_mean(self._noise.T @ normalised / (self.popsize * self.sigma))
        if self.sigma > self.sigma_limit:
            self.sigma *= self.sigma_decay
        self._decay_learning_rate()

    def rms_stdev(self):
        return float(self.sigma)


# ---------------------------------------------------------------- PEPG

class PEPG(MeanCentredStrategy):
    """PEPG (Sehnke et al. 2010) as extended in estool: per-parameter sigma, symmetric
    (antithetic) sampling, a baseline, sigma learning rate with a per-step change limit, Adam on
    the mean, and an elite variant (elite_ratio > 0: the mean moves to the average of the best
    rows instead of following the gradient; learning_rate is then unused).

    top_directions < 1 (ARS's "top-performing directions", Mania et al. 2018): the mean's step
    uses only that share of the mirrored pairs, those whose better side scored highest; the
    others still count in the ranks, the baseline and sigma's update.

    sigma_scale (one positive multiplier per parameter): each parameter's sigma starts at
    sigma_init times its multiplier (SNES takes it too).

    difference_ranks=True: the mean's step weighs each mirrored pair by difference_weights of its two sides'
    fitness (weight-decayed, not ranked) in place of the difference of their population ranks; sigma's update
    keeps the population's ranks.

    average_baseline=True: popsize even, baseline = mean fitness.  False: popsize odd, row 0 is
    the mean itself and its fitness is the baseline.  Rows then are [mean,] mean + eps_k for
    k < popsize // 2, then mean - eps_k.  Defaults are estool's class defaults.
    """

    top_directions = 1.0  # what a PEPG pickled before the option existed (checkpoints) follows: every pair
    difference_ranks = False  # and the population's ranks

    def __init__(self, num_params, sigma_init=0.10, sigma_alpha=0.20, sigma_decay=0.999,
                 sigma_limit=0.01, sigma_max_change=0.2, learning_rate=0.01,
                 learning_rate_decay=0.9999, learning_rate_limit=0.01, elite_ratio=0.0,
                 popsize=256, average_baseline=True, weight_decay=0.01, rank_fitness=True,
                 forget_best=True, seed=None, x0=None, update_rule="adam", top_directions=1.0, sigma_scale=None,
                 momentum=None, max_speed=None, difference_ranks=False):
        super().__init__(num_params, popsize, seed, weight_decay, forget_best, x0, learning_rate,
                         learning_rate_decay, learning_rate_limit, rank_fitness, update_rule, momentum, max_speed)
        self._init_sigma_schedule(sigma_init, sigma_decay, sigma_limit)
        self.sigma_alpha = _require_real("sigma_alpha", sigma_alpha, low=0.0)
        self.sigma_max_change = _require_real("sigma_max_change", sigma_max_change, 0.0, 1.0,
                                              low_open=True, high_open=True)
        self.average_baseline = bool(average_baseline)
        if self.average_baseline and self.popsize % 2:
            raise ValueError(f"PEPG with average_baseline=True needs an even popsize, "
                             f"got {self.popsize}")
        if not self.average_baseline and (self.popsize % 2 == 0 or self.popsize < 3):
            raise ValueError(f"PEPG with average_baseline=False needs an odd popsize >= 3 "
                             f"(row 0 is the mean), got {self.popsize}")
        self.batch_size = self.popsize // 2  # number of antithetic pairs
        self.elite_ratio = _require_real("elite_ratio", elite_ratio, 0.0, 1.0)
        self.elite_popsize = int(2 * self.batch_size * self.elite_ratio)
        if self.elite_ratio > 0 and self.elite_popsize < 1:
            raise ValueError(f"elite_ratio {self.elite_ratio} keeps no row of {self.popsize}")
        self.top_directions = _require_real("top_directions", top_directions, 0.0, 1.0, low_open=True)
        self.difference_ranks = bool(difference_ranks)
        self.sigma = _initial_sigma(self.sigma_init, sigma_scale, self.num_params)

    def _row_offset(self):
        return 0 if self.average_baseline else 1

    def _sample(self, generation_seed):
        epsilon = _standard_normal_rows(generation_seed, self.batch_size, self.num_params)
        epsilon *= self.sigma
        offset = self._row_offset()  # row 0 is the mean itself without the average baseline
        solutions = np.empty((offset + 2 * self.batch_size, self.num_params))
        solutions[:offset] = self.mu
        np.add(self.mu, epsilon, out=solutions[offset:offset + self.batch_size])
        np.subtract(self.mu, epsilon, out=solutions[offset + self.batch_size:])
        return solutions, epsilon

    def _basis(self):
        return self.mu, self._noise  # rows: [mu,] mu + epsilon, mu - epsilon

    def _mirror_row(self, index):
        pair_row = index - self._row_offset()
        return index if pair_row < 0 else self._row_offset() + pair_row % self.batch_size

    def _rebuild(self, index):
        pair_row = index - self._row_offset()
        if pair_row < 0:
            return self.mu.copy()
        pair = pair_row % self.batch_size
        noise = _row_generator(self.generation_seed, pair).standard_normal(self.num_params)
        epsilon = noise * self.sigma
        return self.mu + epsilon if pair_row < self.batch_size else self.mu - epsilon

    def _update(self, fitness, finite):
        shaped = self._shaped(fitness)
        if self.average_baseline:
            baseline, pair_fitness = shaped.mean(), shaped
        else:
            baseline, pair_fitness = shaped[0], shaped[1:]
        plus, minus = pair_fitness[:self.batch_size], pair_fitness[self.batch_size:]
        epsilon = self._noise
        scale = 1.0 if self.rank_fitness else pair_fitness.std()

        if self.elite_popsize > 0:
            elite_rows = np.argsort(-pair_fitness, kind="stable")[:self.elite_popsize]
            self.mu = self.mu + np.concatenate([epsilon, -epsilon])[elite_rows].mean(axis=0)
        elif scale > 0:
            pairs = self._pairs_followed(plus, minus)
            if self.difference_ranks:
                penalised = self._penalised(fitness)[self._row_offset():]
                weights = difference_weights(penalised[:self.batch_size][pairs], penalised[self.batch_size:][pairs])
                self._step_mean(weights @ epsilon[pairs] / (2 * len(weights)))
            else:
                differences = plus[pairs] - minus[pairs]
                self._step_mean(differences @ epsilon[pairs] / (2 * len(differences) * scale))

        if self.sigma_alpha > 0 and scale > 0:
            sigma = self.sigma
            log_likelihood_grad = (epsilon * epsilon - sigma * sigma) / sigma
            advantage = (plus + minus) / 2.0 - baseline
            sigma_gradient = advantage @ log_likelihood_grad / (2 * self.batch_size * scale)
            max_change = self.sigma_max_change * sigma
            change = np.clip(self.sigma_alpha * sigma_gradient, -max_change, max_change)
            self.sigma = np.maximum(sigma + change, SIGMA_FLOOR)
        if self.sigma_decay < 1:
            self.sigma = np.where(self.sigma > self.sigma_limit,
                                  self.sigma * self.sigma_decay, self.sigma)
        self._decay_learning_rate()

    @property
    def top_pairs(self):
        """How many mirrored pairs the mean's step follows (at least one)."""
        return max(1, round(self.batch_size * self.top_directions))

    def _pairs_followed(self, plus, minus):
        """The mirrored pairs the mean's step follows, in their own order: all of them, or the
        top_pairs whose better side is highest (ties: the earlier pair)."""
        if self.top_pairs == self.batch_size:
            return slice(None)
        best_side = np.maximum(plus, minus)
        return np.sort(np.argsort(-best_side, kind="stable")[:self.top_pairs])

    def rms_stdev(self):
        return float(np.sqrt(np.mean(self.sigma * self.sigma)))


# ---------------------------------------------------------------- SNES

def nes_utilities(fitness):
    """NES's rank utilities (Wierstra et al. 2014): log-shaped weights on the better half,
    summing to 0 over the population; tied rows share the utility of their average rank."""
    popsize = fitness.size
    position_from_best = (0.5 - centered_ranks(fitness)) * (popsize - 1) + 1.0  # 1 for the best
    weights = np.maximum(0.0, math.log(popsize / 2.0 + 1.0) - np.log(position_from_best))
    return weights / weights.sum() - 1.0 / popsize


class SNES(EvolutionStrategy):
    """Separable NES (Schaul et al. 2011): a Gaussian with one sigma per parameter; the mean and
    the log-sigmas follow the natural gradient of the rank utilities, with mirrored samples
    (row k and row k + popsize/2). Its defaults are the paper's: mean learning rate 1, sigma
    learning rate (3 + ln n) / (5 sqrt n); nothing to tune but sigma_init and the population.
    """

    def __init__(self, num_params, sigma_init=0.10, popsize=256, center_learning_rate=1.0,
                 sigma_learning_rate=None, weight_decay=0.0, forget_best=True, seed=None, x0=None,
                 sigma_scale=None):
        super().__init__(num_params, popsize, seed, weight_decay, forget_best, x0)
        if self.popsize % 2:
            raise ValueError(f"SNES samples mirrored pairs and needs an even popsize, got {self.popsize}")
        self.sigma_init = _require_real("sigma_init", sigma_init, low=0.0, low_open=True)
        self.center_learning_rate = _require_real("center_learning_rate", center_learning_rate, low=0.0,
                                                  low_open=True)
        if sigma_learning_rate is None:
            sigma_learning_rate = (3.0 + math.log(self.num_params)) / (5.0 * math.sqrt(self.num_params))
        self.sigma_learning_rate = _require_real("sigma_learning_rate", sigma_learning_rate, low=0.0)
        self.mu = _initial_mean(x0, self.num_params)
        self.sigma = _initial_sigma(self.sigma_init, sigma_scale, self.num_params)

    def _sample(self, generation_seed):
        noise = _standard_normal_rows(generation_seed, self.popsize // 2, self.num_params, antithetic=True)
        solutions = self.sigma * noise
        solutions += self.mu
        return solutions, noise

    def _basis(self):
        return self.mu, self.sigma, self._noise[:self.popsize // 2]  # the mirrored rows negate these

    def _mirror_row(self, index):
        return index % (self.popsize // 2)

    def _rebuild(self, index):
        pair = index % (self.popsize // 2)
        noise = _row_generator(self.generation_seed, pair).standard_normal(self.num_params)
        return self.mu + self.sigma * (noise if index == pair else -noise)

    def _update(self, fitness, finite):
        utilities = nes_utilities(self._penalised(fitness))
        noise = self._noise
        self.mu = self.mu + self.center_learning_rate * self.sigma * (utilities @ noise)
        sigma_gradient = utilities @ (noise * noise - 1.0)
        self.sigma = np.maximum(self.sigma * np.exp(0.5 * self.sigma_learning_rate * sigma_gradient), SIGMA_FLOOR)

    def current_param(self):
        """The distribution mean."""
        return self.mu.copy()

    def _set_center(self, params):
        self.mu = params.copy()

    def rms_stdev(self):
        return float(np.sqrt(np.mean(self.sigma * self.sigma)))


# ---------------------------------------------------------------- simple GA

class SimpleGA(EvolutionStrategy):
    """Elitist GA: the best ``elite_ratio`` of (this generation + previous elites) survive; a
    child takes each parameter from one of two random elites (coin toss) plus Gaussian noise.

    forget_best=True drops the previous elites at each selection.  The first population is
    x0 (zeros) plus noise.  Defaults are estool's class defaults.
    """

    def __init__(self, num_params, sigma_init=0.10, sigma_decay=0.999, sigma_limit=0.01,
                 popsize=256, elite_ratio=0.1, forget_best=False, weight_decay=0.01, seed=None,
                 x0=None):
        super().__init__(num_params, popsize, seed, weight_decay, forget_best, x0)
        self._init_sigma_schedule(sigma_init, sigma_decay, sigma_limit)
        self.sigma = self.sigma_init
        self.elite_ratio = _require_real("elite_ratio", elite_ratio, 0.0, 1.0, low_open=True)
        self.elite_popsize = int(self.popsize * self.elite_ratio)
        if self.elite_popsize < 1:
            raise ValueError(f"elite_ratio {self.elite_ratio} keeps no member of a population "
                             f"of {self.popsize}")
        self.elite_params = np.tile(_initial_mean(x0, self.num_params), (self.elite_popsize, 1))
        self.elite_fitness = None  # unknown until the first tell(), or after set_mu()

    def _row_randomness(self, generator):
        parents = generator.integers(0, self.elite_popsize, size=2)
        take_second = generator.random(self.num_params) < 0.5
        noise = generator.standard_normal(self.num_params)
        return parents, take_second, noise

    def _child(self, parents, take_second, noise):
        first, second = self.elite_params[parents[..., 0]], self.elite_params[parents[..., 1]]
        return np.where(take_second, second, first) + self.sigma * noise

    def _sample(self, generation_seed):
        parents = np.empty((self.popsize, 2), dtype=np.int64)
        take_second = np.empty((self.popsize, self.num_params), dtype=bool)
        noise = np.empty((self.popsize, self.num_params))
        streams = _RowStreams(generation_seed, self.popsize)
        for row in range(self.popsize):
            parents[row], take_second[row], noise[row] = self._row_randomness(streams.generator(row))
        return self._child(parents, take_second, noise), None

    def _rebuild(self, index):
        return self._child(*self._row_randomness(_row_generator(self.generation_seed, index)))

    def _update(self, fitness, finite):
        # Below every real fitness, even across generations: a failed row never displaces an elite.
        adjusted = np.where(finite, self._penalised(fitness), -np.finfo(np.float64).max)
        if self.forget_best or self.elite_fitness is None:
            pool_fitness, pool_params = adjusted, self._solutions
        else:
            pool_fitness = np.concatenate([adjusted, self.elite_fitness])
            pool_params = np.concatenate([self._solutions, self.elite_params])
        survivors = np.argsort(-pool_fitness, kind="stable")[:self.elite_popsize]
        self.elite_fitness = pool_fitness[survivors]
        self.elite_params = np.array(pool_params[survivors])
        if self.sigma > self.sigma_limit:
            self.sigma *= self.sigma_decay

    def current_param(self):
        """The best elite."""
        return self.elite_params[0].copy()

    def _set_center(self, params):
        self.elite_params = np.tile(params, (self.elite_popsize, 1))
        self.elite_fitness = None

    def rms_stdev(self):
        return float(self.sigma)


# ---------------------------------------------------------------- construction helpers

OPTIMIZER_CLASSES = (CMAES, PEPG, OpenES, SimpleGA, SNES)


@dataclasses.dataclass(frozen=True)
class OptimizerSpec:
    """What `make_optimizer(name, ...)` builds: a class, estool's train.py presets for it, and
    the options a caller (train.py's flags) may choose beyond sigma_init, seed, popsize and
    weight_decay, which every optimizer takes."""
    name: str
    optimizer_class: type
    presets: typing.Mapping
    accepts: frozenset
    summary: str

    def __post_init__(self):
        object.__setattr__(self, "presets", types.MappingProxyType(dict(self.presets)))  # read-only


_MEAN_FOLLOWING = frozenset({"sigma_decay", "update_rule", "learning_rate", "learning_rate_decay",
                             "learning_rate_limit", "momentum", "max_speed", "rank_fitness"})

# The one list of optimizers: train.py's -o choices, its checks of which flag applies to which
# optimizer, and the README's table all read it.
OPTIMIZERS = {spec.name: spec for spec in (
    OptimizerSpec("cma", CMAES, {"weight_decay": 0.01}, frozenset({"diagonal"}),
                  "CMA-ES through pycma (full covariance up to 1000 parameters, diagonal above)"),
    OptimizerSpec("pepg", PEPG, {"sigma_decay": 0.999, "sigma_alpha": 0.20, "sigma_limit": 0.02,
                                 "learning_rate": 0.01, "learning_rate_decay": 1.0,
                                 "learning_rate_limit": 0.01, "weight_decay": 0.005},
                  _MEAN_FOLLOWING | {"top_directions", "sigma_alpha", "sigma_scale", "difference_ranks"},
                  "PEPG: a per-parameter sigma, mirrored samples, the mean follows a gradient"),
    OptimizerSpec("ses", PEPG, {"sigma_decay": 0.999, "sigma_alpha": 0.20, "sigma_limit": 0.02,
                                "elite_ratio": 0.1, "weight_decay": 0.005},
                  frozenset({"sigma_decay", "sigma_alpha", "sigma_scale"}),
                  "PEPG's elite variant: the mean moves to the best 10%"),
    OptimizerSpec("openes", OpenES, {"sigma_decay": 0.999, "sigma_limit": 0.02, "learning_rate": 0.01,
                                     "learning_rate_decay": 1.0, "learning_rate_limit": 0.01,
                                     "antithetic": True, "weight_decay": 0.005},
                  _MEAN_FOLLOWING | {"antithetic"}, "OpenAI's ES: one sigma, the mean follows a gradient"),
    OptimizerSpec("ga", SimpleGA, {"sigma_decay": 0.999, "sigma_limit": 0.02, "elite_ratio": 0.1,
                                   "weight_decay": 0.005},
                  frozenset({"sigma_decay"}), "a simple genetic algorithm: elites, crossover, mutation"),
    OptimizerSpec("snes", SNES, {"weight_decay": 0.0}, frozenset({"sigma_scale"}),
                  "separable natural ES: a per-parameter sigma adapted by natural gradient"),
)}

OPTIMIZER_NAMES = tuple(OPTIMIZERS)

# The settings that are lengths in parameter space: make_optimizer's step_scale multiplies each one it has.
STEP_LENGTH_SETTINGS = ("sigma_init", "sigma_limit", "learning_rate", "learning_rate_limit", "max_speed")


def make_optimizer(name, num_params, popsize, sigma_init=0.10, seed=None, weight_decay=None, step_scale=1.0,
                   **options):
    """Build the optimizer OPTIMIZERS[name] with its presets (estool's train.py settings);
    ``options`` override any of them.  sigma_init defaults to estool's 0.10.  ``step_scale`` multiplies
    every STEP_LENGTH_SETTINGS value, given or preset, so that the search and its steps are that much longer.

    PEPG and OpenES rank their fitness; PEPG uses the average baseline (an even popsize) and
    OpenES and SNES mirrored sampling (an even popsize).  estool's train.py gave ses an
    elite_ratio of 0.1 where its class default is 0.2; this follows train.py.
    """
    if name not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {name!r}; choose one of {', '.join(OPTIMIZER_NAMES)}")
    optimizer_class, settings = OPTIMIZERS[name].optimizer_class, OPTIMIZERS[name].presets
    settings = dict(settings, sigma_init=sigma_init, seed=seed, popsize=popsize)
    if weight_decay is not None:
        settings["weight_decay"] = weight_decay
    settings.update(options)
    if step_scale != 1.0:
        for key in STEP_LENGTH_SETTINGS:
            if settings.get(key) is not None:
                settings[key] = settings[key] * step_scale
    return optimizer_class(num_params, **settings)
