"""What every rank computes alike: the replicated optimizer (Evolution), its state as plain data, the seeds
derived from (run, stream, generation, index), the generation's digest, and the shaping schedules."""

import math
import warnings
import zlib

import numpy as np

import config
import es
from training.settings import OPTIMIZER_OPTION_SETTINGS, SETTING_DEFAULTS


TRAIN_STREAM, EVAL_STREAM, START_STREAM = 0, 1, 2  # episode seeds of training and evaluations; --init_gain's draw


def model_module():
    """model.py, imported on first use (the one way it is imported here): it loads gymnasium and pybullet, which
    the launcher never needs, and pybullet's build-time banner on stderr is silenced."""
    with config.silenced_stdout(descriptors=(2,)):  # pybullet's build-time banner
        import model
    return model


def episode_job_seed(run_seed, stream, generation, index):
    """The seed of one job's episodes, from the run seed and the job's place in the run only."""
    words = np.random.SeedSequence([run_seed, stream, generation, index]).generate_state(2)
    return int(words[0]) << 32 | int(words[1])


def arrays_digest(*arrays):
    """A checksum of the arrays' exact float64 values, chained in order. It only has to tell two replicas'
    candidates apart, so CRC-32 will do: it reads a 128 x 641 noise matrix in a sixth of blake2b's time, and
    every rank computes it every generation."""
    checksum = 0
    for array in arrays:
        checksum = zlib.crc32(memoryview(np.ascontiguousarray(array, dtype=np.float64)).cast("B"), checksum)
    return "%08x" % checksum


class Evolution:
    """The part of a run that every rank holds identically and advances in lockstep."""

    def __init__(self, optimizer, observation_size=None):
        self.optimizer = optimizer
        self.generation = 0  # generations completed
        self.best_eval_score = None
        self.best_eval_params = None
        self.best_eval_generation = None
        self.best_eval_normalization = None
        self.episode_cap = -1
        # Statistics of every training observation so far (None: observations reach the policy raw).
        self.observation_stats = None if observation_size is None else model_module().ObservationStats(observation_size)
        self._solutions = None
        self._state_digest = None
        self._normalization = None

    def state(self):
        """Everything a resume or a resynchronised worker continues from, as plain data (numbers, arrays,
        lists: es's get_state), taken between generations: a generation asked but not concluded is not in it."""
        normalization = self.best_eval_normalization
        return {"optimizer": self.optimizer.get_state(), "popsize": self.optimizer.popsize,
                "param_count": self.optimizer.num_params,
                "generation": self.generation, "best_eval_score": self.best_eval_score,
                "best_eval_params": self.best_eval_params, "best_eval_generation": self.best_eval_generation,
                "best_eval_normalization": None if normalization is None else {
                    "mean": normalization.mean, "std": normalization.std},
                "episode_cap": self.episode_cap,
                "observation_stats": None if self.observation_stats is None else self.observation_stats.state()}

    @classmethod
    def from_state(cls, settings, game, state):
        """The Evolution `state` holds, taken into one built from the run's own settings (so every option, and
        everything but numbers, is the settings'). ValueError, saying why, if it does not fit them."""
        if not isinstance(state, dict):
            raise ValueError("it holds no run state")
        for key, expected, what in (("popsize", settings.popsize, "its population is %s but -n x -t is %s"),
                                    ("param_count", game.param_count, "it holds %s parameters but the network has %s")):
            if state.get(key) != expected:
                raise ValueError(what % (state.get(key), expected))
        evolution = new_evolution(settings, game)
        evolution.take_state(state, game.input_size)
        return evolution

    def take_state(self, state, input_size):
        """Become what `state` (a state() of an Evolution built alike) holds; ValueError if it does not fit."""
        self.optimizer.set_state(state.get("optimizer"))
        self.generation = _checked(state, "generation", int, minimum=0)
        self.best_eval_score = _checked(state, "best_eval_score", float, optional=True)
        self.best_eval_params = _checked_array(state, "best_eval_params", (self.optimizer.num_params,), optional=True)
        self.best_eval_generation = _checked(state, "best_eval_generation", int, minimum=0, optional=True)
        normalization = state.get("best_eval_normalization")
        self.best_eval_normalization = None if normalization is None else model_module().ObservationNormalization(
            _checked_array(normalization, "mean", (input_size,)), _checked_array(normalization, "std", (input_size,)))
        self.episode_cap = _checked(state, "episode_cap", int, minimum=-1)
        stats = state.get("observation_stats")
        if (stats is None) != (self.observation_stats is None):
            raise ValueError("its observation statistics do not fit the run's --obs_norm")
        if stats is not None:
            self.observation_stats.set_state(stats)
        self._solutions = self._state_digest = self._normalization = None

    def observation_normalization(self):
        """What every rank feeds the policy this generation (fixed until conclude); None: raw observations."""
        if self._normalization is None and self.observation_stats is not None:
            self._normalization = self.observation_stats.normalization()
        return self._normalization

    def candidates(self):
        """This generation's population, asked of the optimizer once."""
        if self._solutions is None:
            self._solutions = self.optimizer.ask()
        return self._solutions

    def params_for(self, job, index):
        """Candidate `index` of `job`'s generation, or the distribution mean for an evaluation."""
        return self.optimizer.current_param() if job.evaluation else self.candidates()[index]

    def state_digest(self):
        """A digest of everything a job of this generation is built from: the candidates (through the arrays
        they are computed from, es's population_basis), the mean and the observation normalisation."""
        if self._state_digest is None:
            self.candidates()  # population_basis() reads the generation asked of the optimizer
            normalization = self.observation_normalization()
            extra = () if normalization is None else (normalization.mean, normalization.std)
            self._state_digest = arrays_digest(*self.optimizer.population_basis(), self.optimizer.current_param(),
                                               *extra)
        return self._state_digest

    def conclude(self, fitness, eval_score, episode_cap, retrain, observation_stats=None):
        """Apply the generation's results; the same inputs give the same state on every rank.

        `observation_stats` are the generation's, summed by candidate; they take effect next generation.
        """
        self.candidates()
        evaluated_mean = np.array(self.optimizer.current_param(), dtype=np.float64)
        evaluated_normalization = self.observation_normalization()
        with warnings.catch_warnings():  # the master reports bad rewards once (summarise), not every rank
            warnings.filterwarnings("ignore", message=".*fitness values are NaN or infinite", category=RuntimeWarning)
            self.optimizer.tell(np.asarray(fitness, dtype=np.float64))
        if eval_score is not None:
            # A non-finite evaluation (an episode whose physics blew up) is never the best.
            if math.isfinite(eval_score) and (self.best_eval_score is None or eval_score > self.best_eval_score):
                self.best_eval_score = eval_score
                self.best_eval_params = evaluated_mean
                self.best_eval_generation = self.generation
                self.best_eval_normalization = evaluated_normalization
            elif retrain and self.best_eval_params is not None:
                self.optimizer.set_mu(self.best_eval_params)
        if observation_stats is not None and self.observation_stats is not None:
            self.observation_stats.add(observation_stats)
        self.episode_cap = episode_cap
        self.generation += 1
        self._solutions = self._state_digest = self._normalization = None


def _checked(state, key, kind, minimum=None, optional=False):
    """state[key] if it is a `kind` (an int counts as a float) of at least `minimum`; else ValueError."""
    value = state.get(key) if isinstance(state, dict) else None
    if value is None and optional:
        return None
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or isinstance(value, bool) or (minimum is not None and value < minimum):
        raise ValueError("its %s is %s" % (key, "missing" if value is None else "not valid"))
    return value


def _checked_array(state, key, shape, optional=False):
    """state[key] as a float64 array of `shape` with finite values; else ValueError."""
    value = state.get(key) if isinstance(state, dict) else None
    if value is None and optional:
        return None
    if not (isinstance(value, np.ndarray) and value.shape == shape and value.dtype.kind == "f"
            and np.isfinite(value).all()):
        raise ValueError("its %s is %s" % (key, "missing" if value is None else "not %d finite numbers" % shape[0]))
    return value.astype(np.float64)


def optimizer_options(settings, game):
    """The optimizer options the settings choose for `game`'s network (unset ones are left to es.py's presets)."""
    options = {option: getattr(settings, name) for name, option in OPTIMIZER_OPTION_SETTINGS.items()
               if getattr(settings, name) != SETTING_DEFAULTS[name]}
    if "sigma_scale" in options:  # --hidden_sigma: a multiplier per parameter, from the network's layout
        options["sigma_scale"] = game.sigma_scale(options["sigma_scale"])
    if "learning_rate" in options and "learning_rate_limit" not in options:
        options["learning_rate_limit"] = options["learning_rate"]  # no decay below the rate given
    return options


FEATURE_PROBE_ROWS = 1024  # unit-variance observations the start network's features are measured on
LINEAR_STEP_SCALE_MAX = 100.0  # beyond it the start's features are all but zero (a tiny --init_gain)


class StepScaleError(ValueError):
    """--match_linear_step met a start whose features are all but zero."""


def linear_step_scale(settings, game, start):
    """--match_linear_step's multiplier of sigma and the learning rate (feature_length_scale); 1 without the flag,
    for a linear policy and for a zero start. StepScaleError beyond LINEAR_STEP_SCALE_MAX."""
    if not settings.match_linear_step:
        return 1.0
    with np.errstate(divide="ignore"):
        scale = feature_length_scale(game, start, settings.seed_start)
    if not scale <= LINEAR_STEP_SCALE_MAX:
        raise StepScaleError("--match_linear_step: the start's features are %.3g times shorter than the "
                             "observations, beyond %g: raise --init_gain or give --match_linear_step 0" % (
                                 scale, LINEAR_STEP_SCALE_MAX))
    return scale


def feature_length_scale(game, params, run_seed):
    """sqrt(observations) / the rms length of the features `params`'s output layer reads, on FEATURE_PROBE_ROWS
    standard normal observations (what --obs_norm feeds) at step 0, drawn from the run seed. A linear policy reads
    the observations themselves, so this multiplier of sigma and the step makes a perturbation of the output layer
    move the actions as far as the same perturbation of a linear policy. Rounded to 3 significant digits, so that
    hosts whose BLAS rounds the probe differently all but surely agree. 1 for a linear policy and a zero start."""
    if len(game.layer_shapes) == 1 or not params.any():
        return 1.0
    policy = model_module().Model(game)
    policy.set_model_params(params)
    rows = np.random.default_rng(episode_job_seed(run_seed, START_STREAM, 0, 1)).standard_normal(
        (FEATURE_PROBE_ROWS, game.input_size))
    features = policy.last_hidden_features(rows, 0)
    return float("%.3g" % math.sqrt(game.input_size / np.mean(np.sum(features ** 2, axis=1))))


def new_evolution(settings, game):
    start = game.starting_params(
        settings.init_gain, np.random.default_rng(episode_job_seed(settings.seed_start, START_STREAM, 0, 0)),
        settings.readout_gain)
    optimizer = es.make_optimizer(settings.optimizer, game.param_count, settings.popsize,
                                  sigma_init=settings.sigma_init, seed=settings.seed_start,
                                  weight_decay=settings.weight_decay, x0=start,
                                  step_scale=linear_step_scale(settings, game, start),
                                  **optimizer_options(settings, game))
    return Evolution(optimizer, game.input_size if settings.obs_norm else None)


def shaping_schedule_fraction(settings, generation):
    """How far the shaping's schedule has moved at `generation`: 0 up to --progress_anneal_start, 1 from
    --progress_anneal_end, linear between, in generations of --progress_anneal_population; a function of the
    generation and the population only, so every rank and layout agree.

    The schedule counts candidates, generation x population, against start and end x the reference population:
    whole numbers, so at the reference population the fraction is the same float as the generations' own."""
    reference = settings.progress_anneal_population or settings.popsize
    candidates = generation * settings.popsize
    start, end = settings.progress_anneal_start * reference, settings.progress_anneal_end * reference
    return 1.0 if candidates >= end else 0.0 if candidates <= start else (candidates - start) / (end - start)


def on_shaping_schedule(settings, generation, value, final_value):
    """`value` moved linearly to `final_value` on the shaping's schedule (`value` throughout if that is None)."""
    if final_value is None:
        return value
    return value + shaping_schedule_fraction(settings, generation) * (final_value - value)


def training_progress_weight(settings, generation):
    """--progress_weight at `generation`: moved to --progress_weight_final on the shaping's schedule, when set."""
    return on_shaping_schedule(settings, generation, settings.progress_weight, settings.progress_weight_final)


def training_max_steps(settings, generation):
    """The cap of a training episode at `generation` (None: uncapped): --train_max_steps, moved to
    --train_max_steps_final on the shaping's schedule, when set."""
    cap = on_shaping_schedule(settings, generation, settings.train_max_steps, settings.train_max_steps_final)
    return cap if cap is None else int(round(cap))
