"""Train a feed-forward policy with an evolution strategy, on one machine or many, over MPI.

    python train.py bullet_racecar -o cma -n 8 -t 4            # starts 8 workers + 1 master itself
    mpirun -np 9 python train.py bullet_racecar -o cma -n 8 -t 4

Rank 0 (the master) runs the generation loop below and owns every file in log/; the other
ranks roll out candidates. Every rank holds the same replica of the optimizer (Evolution),
so a candidate is named by its index and rebuilt where it is evaluated; only fitness and
step counts come back, and each generation ends with the fitness vector sent to all.

Episode seeds come from (run seed, generation, job, episode), never from the rank, so a run
is the same whatever the layout.
"""

import os

import cli

# From the first moment of the launcher or a rank, before the slower imports below: a Ctrl-C during start-up
# ends it with one line, never a traceback. Then a rank's own handling takes over.
if __name__ == "__main__":
    cli.stop_quietly_while_starting()

import mpi_launch

mpi_launch.handle_stop_signals_while_starting()

# Ranks fill the cores already; one BLAS thread each (set before numpy loads).
for _blas_threads_variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_blas_threads_variable, "1")

import argparse
import collections
import contextlib
import dataclasses
import importlib.metadata
import math
import platform
import signal
import sys
import time
import traceback
import typing
import warnings
import zlib
from typing import Optional

import numpy as np

import cli
import config
import es
import mpi_protocol
import run_files
import run_log

# The settings that are optimizer options (es.OPTIMIZERS says which optimizer takes which), by the
# option's name in es.py; weight_decay and sigma_init every optimizer takes.
OPTIMIZER_OPTION_SETTINGS = {"sigma_decay": "sigma_decay", "antithetic": "antithetic", "cma_diagonal": "diagonal",
                             "update_rule": "update_rule", "learning_rate": "learning_rate",
                             "learning_rate_decay": "learning_rate_decay", "learning_rate_limit": "learning_rate_limit",
                             "top_directions": "top_directions", "sigma_alpha": "sigma_alpha"}
TRAIN_STREAM, EVAL_STREAM, START_STREAM = 0, 1, 2  # episode seeds of training and evaluations; --init_gain's draw
JOBS_AHEAD_PER_WORKER = 2  # a worker always has its next job queued, so no round trip is idle
# Short episodes travel several to a message (JobDispatcher.batch_size): rank 0 spends about MESSAGE_COST_S of CPU
# on a job of one candidate and its result (bench/master.py), and batches so that this is at most MASTER_LOAD_TARGET
# of its time: 64 workers on 40 ms episodes (170 ms when they share 2 cores) get their share of 4 candidates in one
# message, 2 workers one unless episodes take under 20 ms. (At 5% the 170 ms episodes went one or two to a message,
# and rank 0 spent 81 and 99 microseconds a candidate against 65-80 at 1%, in 463-580 ms generations against
# 461-562: bench/master.py, alternating runs.)
MESSAGE_COST_S = 100e-6
MASTER_LOAD_TARGET = 0.01
STOP_GRACE_S = 10.0  # how long workers told to stop may take to answer: only an env stuck inside one step needs it
# How often a worker in an episode looks for the master's Stop, between two env steps: a look is an MPI progress
# pass of some microseconds, which every step of a 1 ms env would feel; a stop waits for it at most this long.
STOP_LOOK_S = 0.1
SYNC_INTERVAL_S = 1.0  # how often the journal and checkpoint are synced to disk (a kill needs no sync; a power cut)
# .hist.json and .log.json, which the journal can always rebuild, are rewritten during a run at most this often
# (and whole at every stop): early in a run a rewrite would otherwise come every generation.
TABLE_REWRITE_INTERVAL_S = 1.0
# Once every job of a generation is given, a result only ends the generation if it is the last, and nothing waits on
# the others: the master then sleeps up to this share of the generation so far, or of the last one if that was longer
# (at most GATHER_SLEEP_MAX_S), between looks, so the last result waits unseen at most that share (bench/master.py:
# fewer wake-ups of rank 0).
GATHER_LATENCY_SHARE = 0.02
GATHER_SLEEP_MAX_S = 0.02
# ...and before that, while the quickest of the last GATHER_QUIET_HISTORY gathers says no last result can come yet, it
# sleeps half the time left to that moment (at most GATHER_QUIET_SLEEP_MAX_S, well under the heartbeat's second), so
# the wake-ups of a generation do not grow with its length. A gather that answered a resync request clears that
# history, so the next GATHER_QUIET_HISTORY gathers have no quiet stretch: a drifting worker waits on the master.
GATHER_QUIET_HISTORY = 3
GATHER_QUIET_SLEEP_MAX_S = 0.25
SILENCE_CHECK_S = 0.25  # how often the master compares every worker's clocks with the timeouts
MASTER_ABSENCE_S = 2.0  # a gap this long between the master's looks at its inbox: it was not running
FAILURE_GRACE_S = 10.0  # how long a failed worker waits for the master to end the job before it does
PERTURB_REPLICA_VARIABLE = "TRAIN_TEST_PERTURB_REPLICA_OF_RANK"  # tests: make one worker's replica drift
RESYNC_DELAY_VARIABLE = "TRAIN_TEST_RESYNC_DELAY_S"  # tests: how long that worker waits before it asks for a resync
BATCH_LIMIT_VARIABLE = "TRAIN_TEST_BATCH_LIMIT"  # tests: at most this many candidates a message


class UsageError(Exception):
    """A mistake on the command line; reported in one line with exit status 2."""


@dataclasses.dataclass
class Settings:
    """Everything a run is configured by. Defaults follow estool where it had the flag."""
    game: str = dataclasses.field(metadata={"help": "a game from config.py or any gymnasium id"})
    recipe: bool = dataclasses.field(default=True, metadata={
        "help": "fill what the command line does not give from the game's measured training recipe (the README's "
                "recipe table); 0: the defaults below, estool's network included"})
    optimizer: str = dataclasses.field(default="cma", metadata={
        "flags": ("-o", "--optimizer"), "choices": es.OPTIMIZER_NAMES, "help": "evolution strategy"})
    num_worker: int = dataclasses.field(default=8, metadata={
        "flags": ("-n", "--num_worker"), "help": "worker ranks to start (population = n x t)"})
    num_worker_trial: int = dataclasses.field(default=4, metadata={
        "flags": ("-t", "--num_worker_trial"), "help": "candidates per worker per generation"})
    num_episode: int = dataclasses.field(default=1, metadata={
        "flags": ("-e", "--num_episode"), "help": "episodes averaged into one fitness"})
    eval_steps: int = dataclasses.field(default=25, metadata={
        "help": "evaluate the distribution mean every this many generations (0: only once, when the run stops)"})
    eval_episodes: int = dataclasses.field(default=32, metadata={
        "help": "fresh-seed episodes per evaluation of the mean"})
    antithetic: Optional[bool] = dataclasses.field(default=None, metadata={
        "kind": "switch", "help": "antithetic (mirrored) sampling for openes, on unless 0 (pepg always mirrors)"})
    cap_time: bool = dataclasses.field(default=False, metadata={
        "help": "cap training episodes at twice the previous generation's mean length"})
    retrain: bool = dataclasses.field(default=False, metadata={
        "help": "return to the best evaluated parameters when an evaluation gets worse"})
    seed_start: int = dataclasses.field(default=0, metadata={
        "flags": ("-s", "--seed_start"), "help": "run seed: optimizer and every episode seed derive from it"})
    sigma_init: float = dataclasses.field(default=0.1, metadata={"help": "initial search step size"})
    sigma_decay: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "per-generation sigma decay (openes, pepg, ga); optimizer default if unset"})
    init_gain: float = dataclasses.field(default=0.0, metadata={
        "help": "start the search with every hidden layer's weights at random, N(0, GAIN^2 / its inputs), drawn from "
                "the run seed (as OpenAI's ES starts its networks), the output layer and biases at 0; 0: every "
                "parameter at 0, as estool (a linear policy has no hidden layer, so nothing changes)"})
    weight_decay: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "L2 pull toward zero on the fitness; optimizer default if unset"})
    hidden: Optional[str] = dataclasses.field(default=None, metadata={
        "type": "hidden_layers", "metavar": "SIZES",
        "help": "hidden layer sizes, e.g. 64,32; 0 is a linear policy; game: the game's own (estool's) network"})
    activation: Optional[str] = dataclasses.field(default=None, metadata={
        "choices": config.ACTIVATIONS, "help": "the network's activation, named as in config.py; the game's if unset"})
    time_input: Optional[bool] = dataclasses.field(default=None, metadata={
        "kind": "switch", "help": "feed the policy the episode's time t/1000 as one more input, as estool's networks "
                                  "of the walkers do (0: without it); the game's if unset"})
    obs_norm: bool = dataclasses.field(default=False, metadata={
        "help": "feed the policy observations normalised by the running mean and std of all training episodes"})
    remove_alive_bonus: float = dataclasses.field(default=0.0, metadata={
        "type": "fraction", "nargs": "?", "const": 1.0, "metavar": "FRACTION",
        "help": "train without the per-step alive bonus of pybullet's walkers (a bare flag: all of it; 0.5: half); "
                "evaluations keep the env's reward"})
    train_max_steps: Optional[int] = dataclasses.field(default=None, metadata={
        "help": "cap training episodes at this many steps (evaluations and replays play the env's whole episode)"})
    train_max_steps_final: Optional[int] = dataclasses.field(default=None, metadata={
        "help": "move the cap of --train_max_steps linearly to this between generations --progress_anneal_start "
                "and --progress_anneal_end (unset: the cap stays constant)"})
    fall_penalty: float = dataclasses.field(default=0.0, metadata={
        "help": "subtract this once from a training episode the env ends (a walker's fall), not from one "
                "truncated or capped; negative: add it (the biped's recipe, -100, cancels the 100 BipedalWalker "
                "charges for a fall); evaluations keep the env's reward"})
    progress_weight: float = dataclasses.field(default=1.0, metadata={
        "help": "weigh the progress term of pybullet's walkers' reward by this in training (1: the env's own); "
                "evaluations keep the env's reward"})
    progress_weight_final: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "move --progress_weight linearly to this between generations --progress_anneal_start and "
                "--progress_anneal_end (unset: the weight stays constant)"})
    progress_anneal_start: int = dataclasses.field(default=0, metadata={
        "help": "the generation where the shaping's schedule starts: --progress_weight moves to "
                "--progress_weight_final, --train_max_steps to --train_max_steps_final"})
    progress_anneal_end: int = dataclasses.field(default=0, metadata={
        "help": "the generation from which --progress_weight_final and --train_max_steps_final hold"})
    update_rule: Optional[str] = dataclasses.field(default=None, metadata={
        "choices": tuple(es.UPDATE_RULES), "help": "how pepg and openes move the mean: adam (default), sgd, clipup"})
    learning_rate: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "step size of the mean for pepg and openes (clipup's max speed is twice it); optimizer default if unset"})
    learning_rate_decay: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "pepg and openes multiply the learning rate by this after each generation while it is above "
                "--learning_rate_limit; optimizer default (1: constant) if unset"})
    learning_rate_limit: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "the rate below which --learning_rate_decay stops (needed with it)"})
    top_directions: float = dataclasses.field(default=1.0, metadata={
        "help": "pepg's mean follows only this share of its mirrored pairs, those whose better side scored highest "
                "(ARS's top directions); 1: all of them"})
    sigma_alpha: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "the learning rate of pepg's per-parameter sigma (0: sigma moves only by --sigma_decay, as ARS's "
                "fixed noise); optimizer default (0.2) if unset"})
    cma_diagonal: bool = dataclasses.field(default=False, metadata={
        "help": "separable (diagonal) CMA-ES at any size: learns faster, costs O(n); automatic above 1000 parameters"})
    common_seeds: bool = dataclasses.field(default=False, metadata={
        "help": "every candidate of a generation plays the same episode seeds (common random numbers)"})
    batch_mode: str = dataclasses.field(default="mean", metadata={
        "choices": ("mean", "min"), "help": "how a candidate's episode rewards make one fitness"})
    generations: Optional[int] = dataclasses.field(default=None, metadata={
        "help": "stop after this many generations in all (a resumed run counts those it has)"})
    steps: Optional[int] = dataclasses.field(default=None, metadata={
        "help": "stop after this many training env steps in all (evaluations not counted; a resumed run counts its own)"})
    target: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "stop when an evaluation of the mean reaches this score"})
    time_limit: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "stop after this many seconds of this invocation"})
    silence_timeout: float = dataclasses.field(default=60.0, metadata={
        "help": "end the run when a worker holding jobs has sent nothing at all, not even the heartbeat it sends "
                "every second while it steps, for this many seconds: its host is unreachable or the rank is stuck; "
                "a worker that hears nothing from the master that long ends itself (0: wait forever)"})
    job_timeout: float = dataclasses.field(default=600.0, metadata={
        "help": "end the run if a worker holding jobs returns nothing for this many seconds, at least 1 "
                "(0: wait forever)"})
    resume: bool = dataclasses.field(default=False, metadata={
        "help": "continue the run saved in log_dir from its last completed generation"})
    fresh: bool = dataclasses.field(default=False, metadata={
        "help": "start over even if log_dir holds a checkpoint of this run"})
    log_dir: str = dataclasses.field(default="log", metadata={"help": "where the run's files go"})
    restarts: int = dataclasses.field(default=0, metadata={
        "help": "when the MPI job fails (a rank or its host lost), resume it from its checkpoint, up to this many "
                "times (train.py's own launch only, not under mpirun)"})
    hostfile: Optional[str] = dataclasses.field(default=None, metadata={
        "metavar": "HOSTS", "help": "start the ranks on the hosts this file names (host or host:slots a line), "
                                    "as mpiexec -f HOSTS does"})
    logger: tuple = dataclasses.field(default=(), metadata={
        "type": "logger_names", "metavar": "NAMES",
        "help": "also log every generation to csv (NAME.hist.csv, NAME.log.csv) and/or tensorboard "
                "(log_dir/tensorboard/NAME), e.g. csv,tensorboard"})
    chosen_run_name: Optional[str] = dataclasses.field(default=None, metadata={
        "flags": ("--run_name",), "type": "file_name", "metavar": "NAME",
        "help": "name the run's files NAME.* instead of GAME.OPTIMIZER.EPISODES.POP[.seedS]; a NAME ending like a "
                "run file's suffix (R.best, R.lock, ...) is refused, as its files would mix with run R's"})

    @property
    def popsize(self):
        return self.num_worker * self.num_worker_trial

    @property
    def run_name(self):
        if self.chosen_run_name is not None:
            return self.chosen_run_name
        return run_files.run_name(self.game + network_tag(self), self.optimizer, self.num_episode, self.popsize,
                                  self.seed_start)


SETTING_DEFAULTS = {field.name: field.default for field in dataclasses.fields(Settings)}


def network_tag(settings):
    """'' for the game's own network, else '-h64-32', '-h0' (linear), '-h0-relu', '-h0-notime' (no time input):
    keeps runs of other networks apart."""
    tag = "" if settings.hidden is None else "-h" + settings.hidden.replace(",", "-")
    tag += "" if settings.activation is None else "-" + settings.activation
    return tag + {None: "", True: "-time", False: "-notime"}[settings.time_input]


def hidden_layers(text):
    """`--hidden 64,32` -> '64,32'; `--hidden 0` -> '0' (a linear policy); `--hidden game` -> None (the game's own)."""
    if text == "game":
        return None
    sizes = layer_sizes(text)
    if sizes is None:
        raise argparse.ArgumentTypeError("expected layer sizes such as 64,32 or 0 for a linear policy, got %s"
                                         % cli.quoted(text))
    return ",".join(map(str, sizes)) or "0"


def logger_names(text):
    """`csv,tensorboard` -> ('csv', 'tensorboard'); '' or `none` -> ()."""
    names = tuple(name for name in text.split(",") if name and name != "none")
    unknown = [name for name in names if name not in run_log.LOGGERS]
    if unknown:
        raise argparse.ArgumentTypeError("unknown logger %s: choose from %s" % (cli.quoted(unknown[0]),
                                                                               ", ".join(run_log.LOGGERS)))
    return tuple(dict.fromkeys(names))


def file_name(text):
    """A name for a run's files: letters, digits, `.`, `_`, `+` and `-`, not starting with `.`."""
    if not text or text.startswith(".") or run_files.safe_file_name(text) != text or len(text) > 200:
        raise argparse.ArgumentTypeError("expected a name of letters, digits, '.', '_', '+' and '-' not starting "
                                         "with '.', got %s" % cli.quoted(text))
    return text


def fraction(text):
    """A number from 0 to 1."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError("expected a fraction from 0 to 1, got %s" % cli.quoted(text))
    return value


def layer_sizes(hidden):
    """The hidden sizes a --hidden value names, () for '0'; None if it names none."""
    try:
        sizes = tuple(int(part) for part in hidden.split(","))
    except ValueError:
        return None
    if sizes == (0,):
        return ()
    return sizes if all(0 < size <= 100_000 for size in sizes) and len(sizes) <= 16 else None


def game_of(settings):
    """The game a run trains: the named game, played by the network its settings choose."""
    game = config.get_game(settings.game)
    hidden = None if settings.hidden is None else layer_sizes(settings.hidden)
    time_factor = None if settings.time_input is None else (config.TIME_FACTOR if settings.time_input else 0)
    return config.with_network(game, hidden, settings.activation, time_factor)


# What a resume takes from its own command line; everything else comes from the checkpoint.
# The layout (-n, -t) is the command's too: the launcher started its ranks, and n x t is in the run's name.
INVOCATION_SETTINGS = ("num_worker", "num_worker_trial", "generations", "target", "time_limit", "job_timeout",
                       "silence_timeout",
                       "log_dir", "restarts", "logger", "hostfile")


def switch(text):
    """A flag's value as estool wrote them (`--retrain 1`) or as a bare flag (`--retrain`)."""
    lowered = text.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError("expected 1 or 0, got %s" % cli.quoted(text))


def value_type(field):
    """int for `int` and `Optional[int]`, and so on."""
    arguments = [argument for argument in typing.get_args(field.type) if argument is not type(None)]
    return arguments[0] if arguments else field.type


def build_parser():
    parser = cli.OneLineErrorParser(
        prog="train.py", description="Train a policy with evolution strategies over MPI.")
    for field in dataclasses.fields(Settings):
        meta = dict(field.metadata)
        flags = meta.pop("flags", None) or ("--" + field.name,)
        kind = meta.pop("kind", None)
        if field.default is dataclasses.MISSING:
            parser.add_argument(field.name, **meta)
        elif field.type is bool or kind == "switch":
            parser.add_argument(*flags, dest=field.name, type=switch, nargs="?", const=True, default=field.default,
                                metavar="0|1", **meta)
        else:
            parse = globals()[meta.pop("type")] if "type" in meta else value_type(field)
            parser.add_argument(*flags, dest=field.name, type=parse, default=field.default, **meta)
    return parser


def parse_settings(argv):
    return with_recipe(Settings(**vars(build_parser().parse_args(argv))), settings_given(argv))


def with_recipe(settings, names_given):
    """`settings` with the game's measured training recipe (config.TRAINING_RECIPES) wherever the
    command line gave no value; the recipe's optimizer settings only when its optimizer is the run's."""
    recipe = config.TRAINING_RECIPES.get(settings.game) if settings.recipe else None
    if recipe is None:
        return settings
    chosen = {name: value for name, value in recipe.items() if name != "optimizer_settings"}
    optimizer = settings.optimizer if "optimizer" in names_given else chosen.get("optimizer", settings.optimizer)
    if optimizer == chosen.get("optimizer"):
        chosen.update(recipe.get("optimizer_settings", {}))
    return dataclasses.replace(settings, **{name: value for name, value in chosen.items() if name not in names_given})


def settings_given(argv):
    """The names of the settings `argv` spells out, defaults left out."""
    not_given = object()  # not a string, so argparse leaves it as it is
    parser = build_parser()
    parser.set_defaults(**{field.name: not_given for field in dataclasses.fields(Settings)})
    return {name for name, value in vars(parser.parse_args(argv)).items() if value is not not_given}


def recipe_flags(game_name):
    """A game's recipe as the flags that spell it out, for the README's table."""
    recipe = dict(config.TRAINING_RECIPES[game_name])
    recipe.update(recipe.pop("optimizer_settings", {}))
    flags = {field.name: (dict(field.metadata).get("flags") or ("--" + field.name,))[-1]
             for field in dataclasses.fields(Settings)}
    words = []
    for name, value in recipe.items():
        words.append(flags[name] if value is True else "%s %s" % (flags[name], "0" if value is False else value))
    return " ".join(words)


# Upper bounds on counts and sizes: far beyond any real run, low enough that nothing is built for minutes
# or runs out of memory before the check that would have refused it.
COUNT_LIMITS = {"num_worker": 100_000, "num_worker_trial": 100_000, "num_episode": 100_000, "eval_episodes": 100_000,
                "eval_steps": 10**9, "generations": 10**9, "steps": 10**15}
SIGMA_INIT_RANGE = (1e-8, 1e4)
INIT_GAIN_MAX = 100.0  # weights of 100 / sqrt(inputs) already saturate every tanh unit
LEARNING_RATE_RANGE = (1e-9, 1e3)
WEIGHT_DECAY_MAX = 1e3
SHAPING_LIMIT = 1e6  # --fall_penalty
PROGRESS_WEIGHT_MAX = 1e3
SECONDS_LIMIT = 10**9  # about 30 years: --time_limit, --job_timeout
# The shortest --job_timeout: the master looks at its clocks every SILENCE_CHECK_S, and a shorter limit would end runs
# whose every episode merely takes a second (its message would say "returned nothing for 0 s").
JOB_TIMEOUT_MIN_S = 1.0
RANK_MEMORY_BYTES = 150 << 20  # what one rank takes, roughly (a bullet_ant worker measured 136 MiB resident here)


def machine_memory_bytes():
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_settings(settings, run_lock=None):
    """Catch nonsense before any rank starts; returns the game. Raises UsageError.

    `run_lock` is the run's lock when the caller (rank 0) holds it; the launcher, which does not,
    only checks that no other run holds it, so a second start is refused before any rank starts.
    """
    game = check_values(settings)
    try:
        os.makedirs(settings.log_dir, exist_ok=True)
    except OSError as error:
        raise UsageError("cannot create --log_dir %s (%s)" % (cli.shown(settings.log_dir), error.strerror)) from None
    if not os.access(settings.log_dir, os.W_OK):
        raise UsageError("--log_dir %s is not writable: pick another directory" % cli.shown(settings.log_dir))
    if run_lock is None:
        take_run_lock(settings).release()
    if not settings.resume:
        check_aside_directory(settings)
    checkpoint = run_files.run_paths(settings.log_dir, settings.run_name)["checkpoint"]
    if settings.resume:
        load_resume_point(checkpoint, settings)
    elif not settings.fresh:
        for held in (checkpoint, legacy_checkpoint_path(settings)):
            if os.path.lexists(held):
                raise UsageError("%s already holds this run: add --resume to continue it or --fresh to start over"
                                 % held)
    return game


def legacy_checkpoint_path(settings):
    """Where the run's checkpoint was, in the pickle format before v3 (refused, and set aside by --fresh)."""
    return os.path.join(settings.log_dir, settings.run_name + run_files.LEGACY_CHECKPOINT_SUFFIX)


def check_ranks_fit(settings):
    """Refuse a self-launch whose ranks, all on this machine, cannot fit in its memory."""
    if settings.hostfile:
        return  # spread over hosts: each host's share is the launcher's business
    needed = (settings.num_worker + 1) * RANK_MEMORY_BYTES
    if needed > machine_memory_bytes():
        raise UsageError("-n %d starts %d ranks on this machine, about %.0f GiB at %d MiB each, but it has %.1f GiB: "
                         "lower -n (and raise -t), or spread the ranks over hosts" % (
                             settings.num_worker, settings.num_worker + 1, needed / 2**30, RANK_MEMORY_BYTES >> 20,
                             machine_memory_bytes() / 2**30))


def check_aside_directory(settings):
    """A new run moves the old files into NAME.replaced/, which it makes and later deletes: refuse anything
    else at that path (a symbolic link, even a dangling one, or a file), which is never followed nor removed."""
    aside = run_files.aside_path(settings.log_dir, settings.run_name)
    if os.path.lexists(aside) and not run_files.is_real_directory(aside):
        raise UsageError("%s is %s, not the directory a new run sets the old run's files aside in: move it away "
                         "or remove it, then start again" % (cli.shown(aside), cli.kind_of(os.lstat(aside).st_mode)))


def take_run_lock(settings):
    """The run's lock, held by this process from now on; UsageError naming the holder if another run has it."""
    try:
        os.makedirs(settings.log_dir, exist_ok=True)
        return run_files.RunLock(run_files.lock_path(settings.log_dir, settings.run_name)).acquire()
    except run_files.RunLockedError as error:
        raise UsageError(str(error)) from None
    except OSError as error:
        raise UsageError("cannot lock the run in --log_dir %s (%s)" % (cli.shown(settings.log_dir),
                                                                         error.strerror)) from None


def flag_of(field):
    """The flag that sets a Settings field, as the help spells it: --num_worker, --run_name."""
    return (dict(field.metadata).get("flags") or ("--" + field.name,))[-1]


def check_types(settings):
    """Every setting of the type its field says, a whole number within 64 bits: a checkpoint's settings come
    from a file, and what a refusal quotes of them stays short."""
    for field in dataclasses.fields(Settings):
        value, kind = getattr(settings, field.name), value_type(field)
        if value is None and type(None) in typing.get_args(field.type):
            continue
        if kind is float:
            fits = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif kind is int:
            fits = isinstance(value, int) and not isinstance(value, bool) and -2**63 <= value < 2**63
        elif kind is tuple:  # --logger's names (a list once the settings went through JSON)
            fits = isinstance(value, (tuple, list)) and all(isinstance(item, str) for item in value)
        else:
            fits = type(value) is kind
        if not fits:
            expected = {int: "a whole number of at most 19 digits", float: "a number", bool: "1 or 0",
                        str: "a text", tuple: "a list of names"}[kind]
            raise UsageError("%s must be %s, got %s" % (flag_of(field), expected, cli.quoted(value)))


def reserved_run_name_endings():
    """{ending: a suffix starting with it}: what a run name may not end in, the first part of every suffix of a
    run's files (run R.best would write R.best.json, run R's best file, under a lock of its own)."""
    suffixes = list(run_files.SUFFIXES.values()) + list(run_log.CSV_SUFFIXES.values()) + [
        run_files.LOCK_SUFFIX, run_files.ASIDE_SUFFIX, run_files.LEGACY_CHECKPOINT_SUFFIX]
    return {"." + suffix.split(".")[1]: suffix for suffix in reversed(suffixes)}


def check_run_name(settings):
    """A run name of file-name characters that cannot be taken for another run's file."""
    if settings.chosen_run_name is not None:
        try:
            file_name(settings.chosen_run_name)
        except argparse.ArgumentTypeError as error:
            raise UsageError("--run_name: %s" % error) from None
    name = settings.run_name
    endings = reserved_run_name_endings()
    for ending, suffix in endings.items():
        if name.endswith(ending):
            owner = name[:-len(ending)]
            raise UsageError("--run_name %s ends in %s, like the files of the run %s (%s): the two runs' files would "
                             "be mixed up; give a name that ends in none of %s" % (
                                 name, ending, owner, owner + suffix, ", ".join(sorted(endings))))


def check_values(settings):
    """The checks of check_settings that need no file: every number sane, the game known; returns the game."""
    check_types(settings)
    check_run_name(settings)
    positive = ("num_worker", "num_worker_trial", "num_episode", "eval_episodes")
    if not 0 <= settings.restarts <= 1000:
        raise UsageError("--restarts must be from 0 to 1000, got %d" % settings.restarts)
    for name, limit in COUNT_LIMITS.items():
        value = getattr(settings, name)
        if value is not None and value > limit:
            raise UsageError("--%s %d is beyond any run this trains (at most %d)" % (name, value, limit))
    if settings.eval_steps < 0:
        raise UsageError("--eval_steps must be 0 (evaluate only at the stop) or more, got %d" % settings.eval_steps)
    if settings.steps is not None and settings.steps < 1:
        raise UsageError("--steps must be at least 1 environment step, got %d" % settings.steps)
    for name in ("learning_rate", "learning_rate_limit"):
        value = getattr(settings, name)
        if value is not None and not LEARNING_RATE_RANGE[0] <= value <= LEARNING_RATE_RANGE[1]:
            raise UsageError("--%s must be from %g to %g, got %s" % (name, *LEARNING_RATE_RANGE, value))
    for name, option in OPTIMIZER_OPTION_SETTINGS.items():
        if getattr(settings, name) != SETTING_DEFAULTS[name] and option not in es.OPTIMIZERS[settings.optimizer].accepts:
            takers = [spec.name for spec in es.OPTIMIZERS.values() if option in spec.accepts]
            raise UsageError("--%s does not apply to -o %s; it applies to %s" % (
                name, settings.optimizer, ", ".join("-o " + taker for taker in takers)))
    for name in positive:
        if getattr(settings, name) < 1:
            raise UsageError("--%s must be at least 1, got %d" % (name, getattr(settings, name)))
    if settings.popsize < 2:
        raise UsageError("the population n x t must be at least 2: raise -n or -t")
    if not SIGMA_INIT_RANGE[0] <= settings.sigma_init <= SIGMA_INIT_RANGE[1]:
        raise UsageError("--sigma_init must be from %g to %g, got %s" % (*SIGMA_INIT_RANGE, settings.sigma_init))
    if not 0 <= settings.init_gain <= INIT_GAIN_MAX:
        raise UsageError("--init_gain must be from 0 to %g, got %s" % (INIT_GAIN_MAX, settings.init_gain))
    if not 0 < settings.top_directions <= 1:
        raise UsageError("--top_directions must be a share in (0, 1], got %s" % settings.top_directions)
    if settings.sigma_alpha is not None and not 0 <= settings.sigma_alpha <= 1:
        raise UsageError("--sigma_alpha must be from 0 to 1, got %s" % settings.sigma_alpha)
    for name in ("sigma_decay", "learning_rate_decay"):  # per-generation factors
        factor = getattr(settings, name)
        if factor is not None and not 0 < factor <= 1:
            raise UsageError("--%s must be in (0, 1], got %s" % (name, factor))
    if settings.learning_rate_decay not in (None, 1.0) and settings.learning_rate_limit is None:
        raise UsageError("--learning_rate_decay needs --learning_rate_limit, the rate where the decay stops "
                         "(else it would stop at once, at the optimizer's preset or at --learning_rate)")
    if settings.weight_decay is not None and not (0 <= settings.weight_decay <= WEIGHT_DECAY_MAX):
        raise UsageError("--weight_decay must be from 0 to %g, got %s" % (WEIGHT_DECAY_MAX, settings.weight_decay))
    if settings.generations is not None and settings.generations < 1:
        raise UsageError("--generations must be at least 1, got %d" % settings.generations)
    if settings.time_limit is not None and not 0.001 <= settings.time_limit <= SECONDS_LIMIT:
        raise UsageError("--time_limit must be from 0.001 to %d seconds, got %s" % (SECONDS_LIMIT, settings.time_limit))
    if not (settings.silence_timeout == 0 or 3 * mpi_protocol.HEARTBEAT_S <= settings.silence_timeout <= SECONDS_LIMIT):
        raise UsageError("--silence_timeout must be 0 (wait forever) or from %g to %d seconds, got %s"
                         % (3 * mpi_protocol.HEARTBEAT_S, SECONDS_LIMIT, settings.silence_timeout))
    if not (settings.job_timeout == 0 or JOB_TIMEOUT_MIN_S <= settings.job_timeout <= SECONDS_LIMIT):
        raise UsageError("--job_timeout must be 0 (no limit) or from %g to %d seconds, got %s"
                         % (JOB_TIMEOUT_MIN_S, SECONDS_LIMIT, settings.job_timeout))
    if settings.target is not None and not math.isfinite(settings.target):
        raise UsageError("--target must be a finite score")
    if not 0 <= settings.seed_start < 2**63:
        raise UsageError("--seed_start must be from 0 to 2**63 - 1, got %d" % settings.seed_start)
    if settings.resume and settings.fresh:
        raise UsageError("--resume and --fresh contradict each other: pick one")
    try:
        game = game_of(settings)
    except config.UnknownGameError as error:
        raise UsageError(str(error)) from None
    if settings.remove_alive_bonus > 0 and game.alive_bonus == 0:
        raise UsageError("%s pays no alive bonus (config.py knows one for pybullet's walkers only): drop "
                         "--remove_alive_bonus" % settings.game)
    for name in ("train_max_steps", "train_max_steps_final"):
        cap = getattr(settings, name)
        if cap is not None and not 1 <= cap <= COUNT_LIMITS["steps"]:
            raise UsageError("--%s must be at least 1 step, got %d" % (name, cap))
    if settings.train_max_steps_final is not None and settings.train_max_steps is None:
        raise UsageError("--train_max_steps_final moves the cap of --train_max_steps: give --train_max_steps too")
    if not (math.isfinite(settings.fall_penalty) and abs(settings.fall_penalty) <= SHAPING_LIMIT):
        raise UsageError("--fall_penalty must be a finite number from -%g to %g, got %s"
                         % (SHAPING_LIMIT, SHAPING_LIMIT, settings.fall_penalty))
    for name in ("progress_weight", "progress_weight_final"):
        weight = getattr(settings, name)
        if weight is not None and not (math.isfinite(weight) and 0 <= weight <= PROGRESS_WEIGHT_MAX):
            raise UsageError("--%s must be from 0 to %g, got %s" % (name, PROGRESS_WEIGHT_MAX, weight))
    if not 0 <= settings.progress_anneal_start <= settings.progress_anneal_end <= COUNT_LIMITS["generations"]:
        raise UsageError("--progress_anneal_start and --progress_anneal_end must be generations with 0 <= start <= end, "
                         "got %d and %d" % (settings.progress_anneal_start, settings.progress_anneal_end))
    if (settings.progress_weight != 1.0 or settings.progress_weight_final not in (None, 1.0)) and game.alive_bonus == 0:
        raise UsageError("%s is not one of pybullet's walkers, whose reward has a progress term: drop "
                         "--progress_weight" % settings.game)
    # ask() builds the population (popsize x parameters doubles) a few times over: refuse what cannot fit.
    population_bytes = 4 * 8 * settings.popsize * game.param_count
    if population_bytes > machine_memory_bytes() // 2:
        raise UsageError("a population of %d candidates of %d parameters needs about %.1f GiB, more than half of "
                         "this machine's %.1f GiB: lower -n or -t" % (
                             settings.popsize, game.param_count, population_bytes / 2**30, machine_memory_bytes() / 2**30))
    try:
        new_evolution(settings, game)
    except ValueError as error:  # settings the optimizer itself refuses, e.g. no elite in a tiny population
        raise UsageError("-o %s: %s: change -n, -t or the optimizer's settings" % (settings.optimizer, error)) from None
    return game


def settings_from_checkpoint(saved, **overrides):
    """The Settings a checkpoint was written with (a dict), fields added since then at their defaults; TypeError
    if a value is not of its field's kind (a file's values are data: never taken for another kind)."""
    if dataclasses.is_dataclass(saved):  # checkpoints written before settings were saved as a dict
        saved = vars(saved)
    fields = {field.name: field for field in dataclasses.fields(Settings)}
    taken = {}
    for name, value in saved.items():
        if name in fields and name not in overrides:
            taken[name] = setting_of_its_kind(fields[name], value)
    return Settings(**dict(taken, **overrides))


def setting_of_its_kind(field, value):
    """`value` as `field`'s kind (a JSON list for a tuple, an int for a float); TypeError if it is not one."""
    kind = value_type(field)
    if value is None and type(None) in typing.get_args(field.type):
        return None
    if kind is tuple and isinstance(value, (list, tuple)) and all(isinstance(item, str) for item in value):
        return tuple(value)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, kind) and (kind is bool or not isinstance(value, bool)):
        return value
    raise TypeError("its setting %s is not a %s" % (field.name, kind.__name__))


def ignored_on_resume(command_settings, saved_settings, names_given):
    """A note for each setting the resume command gave (`names_given`) that the checkpoint's value overrides."""
    notes = []
    for name in sorted(names_given - set(INVOCATION_SETTINGS)):
        given, kept = getattr(command_settings, name), getattr(saved_settings, name)
        if given != kept:
            notes.append("note: --%s %s is ignored: a resumed run keeps its checkpoint's %s" % (name, given, kept))
    return notes


def journal_rows(checkpoint, journal, counts):
    """{"history_rows": [...], "evaluation_rows": [...]}: the first of the rows in `journal`, as many as `counts`
    says `checkpoint`'s run has; UsageError if the journal holds fewer."""
    if not (isinstance(counts, dict) and all(isinstance(counts.get(kind), int) for kind in ("history", "evaluations"))):
        raise UsageError("%s has no valid row counts: it is damaged or not ours; start over with --fresh" % checkpoint)
    try:
        documents = run_files.read_json_lines(journal, "it holds the run's rows: put back the journal train.py "
                                                       "wrote, or start over with --fresh")
    except cli.InputFileError as error:
        raise UsageError(str(error)) from None
    history = [document["generation"] for document in documents if isinstance(document.get("generation"), dict)]
    evaluations = [document["evaluation"] for document in documents if isinstance(document.get("evaluation"), dict)]
    if len(history) < counts["history"] or len(evaluations) < counts["evaluations"]:
        raise UsageError("%s holds %d generation and %d evaluation rows but the checkpoint has %d and %d: it is "
                         "damaged; start over with --fresh" % (journal, len(history), len(evaluations),
                                                              counts["history"], counts["evaluations"]))
    return {"history_rows": history[:counts["history"]], "evaluation_rows": evaluations[:counts["evaluations"]]}


def load_resume_point(checkpoint, command_settings):
    """(settings, game, evolution, saved) of the checkpoint that `command_settings` resumes, every part checked
    first: a missing, damaged, foreign or inconsistent checkpoint is a one-line UsageError before any rank starts."""
    legacy = legacy_checkpoint_path(command_settings)
    if not os.path.exists(checkpoint) and os.path.lexists(legacy):
        raise UsageError(run_files.legacy_refusal(legacy))
    if not os.path.exists(checkpoint):
        aside = run_files.aside_path(command_settings.log_dir, command_settings.run_name)
        if os.path.exists(os.path.join(aside, os.path.basename(checkpoint))):
            raise UsageError("no checkpoint %s to resume, but a --fresh start stopped before its first generation "
                             "left the old run's files in %s: move them back to resume it" % (checkpoint, aside))
        raise UsageError("no checkpoint %s to resume: run without --resume to start it" % checkpoint)
    try:
        saved = run_files.read_checkpoint(checkpoint)
        if "history_rows" not in saved:  # rows live in the journal; the checkpoint says how many are the run's
            journal = run_files.run_paths(command_settings.log_dir, command_settings.run_name)["journal"]
            saved.update(journal_rows(checkpoint, journal, saved.get("rows")))
        for key, kinds in (("settings", dict), ("evolution", dict), ("history_rows", list),
                           ("evaluation_rows", list), ("elapsed_s", (int, float))):
            if not isinstance(saved.get(key), kinds):
                raise UsageError("%s has no valid %r: it is damaged or not ours; start over with --fresh"
                                 % (checkpoint, key))
    except run_files.CheckpointError as error:
        raise UsageError(str(error)) from None
    invocation = {name: getattr(command_settings, name) for name in INVOCATION_SETTINGS}
    try:
        settings = settings_from_checkpoint(saved["settings"], resume=True, **invocation)
    except TypeError as error:  # a setting without a default (the game) is missing, or one is of another kind
        raise UsageError("%s does not hold valid settings (%s): start over with --fresh" % (
            checkpoint, cli.shortened(str(error)))) from None
    if settings.game != command_settings.game:  # checked before the game is looked up: a game id can name a module
        raise UsageError("%s holds a run of %s, not of %s: resume it with that game, or start over with --fresh" % (
            checkpoint, cli.quoted(settings.game),
            command_settings.game))
    try:
        game = check_values(settings)
    except UsageError as error:
        raise UsageError("%s holds settings this train.py refuses (%s): start over with --fresh" % (checkpoint, error)) from None
    problems = []
    if settings.run_name != command_settings.run_name:
        problems.append("it holds the run %s, not %s" % (settings.run_name, command_settings.run_name))
    try:
        evolution = Evolution.from_state(settings, game, saved["evolution"])
    except ValueError as error:  # plain_state.StateMismatch among them
        problems.append(str(error))
    else:
        if evolution.generation != len(saved["history_rows"]):
            problems.append("it has %d generations but %d history rows" % (
                evolution.generation, len(saved["history_rows"])))
    if problems:
        raise UsageError("%s cannot be resumed: %s; start over with --fresh" % (checkpoint, "; ".join(problems)))
    return settings, game, evolution, saved


def model_module():
    """model.py, imported on first use: it loads gymnasium and pybullet, which the launcher never needs."""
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


def optimizer_options(settings):
    """The optimizer options the settings choose (unset ones are left to es.py's presets)."""
    options = {option: getattr(settings, name) for name, option in OPTIMIZER_OPTION_SETTINGS.items()
               if getattr(settings, name) != SETTING_DEFAULTS[name]}
    if "learning_rate" in options and "learning_rate_limit" not in options:
        options["learning_rate_limit"] = options["learning_rate"]  # no decay below the rate given
    return options


def new_evolution(settings, game):
    start = game.starting_params(
        settings.init_gain, np.random.default_rng(episode_job_seed(settings.seed_start, START_STREAM, 0, 0)))
    optimizer = es.make_optimizer(settings.optimizer, game.param_count, settings.popsize, sigma_init=settings.sigma_init,
                                  seed=settings.seed_start, weight_decay=settings.weight_decay, x0=start,
                                  **optimizer_options(settings))
    return Evolution(optimizer, game.input_size if settings.obs_norm else None)


# --------------------------------------------------------------------------- master


def plan_jobs(settings, evolution):
    """The jobs of the next generation: every candidate, then the mean's evaluation when due
    (the dispatcher cuts them into as many messages as it needs)."""
    generation = evolution.generation
    digest = evolution.state_digest()
    jobs = [mpi_protocol.Job(generation, 0, settings.popsize, settings.num_episode, False, evolution.episode_cap,
                             digest)]
    if settings.eval_steps and generation % settings.eval_steps == settings.eval_steps - 1:
        jobs.append(evaluation_job(settings, generation, digest))
    return jobs


def evaluation_job(settings, generation, digest):
    """--eval_episodes fresh episodes of the distribution mean, seeded by the generation it is evaluated at."""
    return mpi_protocol.Job(generation, 0, settings.eval_episodes, 1, True, -1, digest)


def candidate_seed(settings, job, index):
    """The seed of candidate (or evaluation episode) `index` of `job`: from the run seed, the stream, the
    generation and the index only, so the batch it travels in and the worker that plays it never matter."""
    if job.evaluation:
        return episode_job_seed(settings.seed_start, EVAL_STREAM, job.generation, index)
    return episode_job_seed(settings.seed_start, TRAIN_STREAM, job.generation, 0 if settings.common_seeds else index)


INTERRUPTED = ("interrupted",)  # what a wait returns when a stop signal came first


class RunEndingError(RuntimeError):
    """The master must end the whole job; the message, one line, says why (any traceback is elsewhere)."""


class WorkerSilentError(RunEndingError):
    """A worker returned nothing for longer than --job_timeout; the message names its rank and job."""


class WorkerFailedError(RunEndingError):
    """A worker reported a Failure; the message is its one-line account (rank, game, episode seed)."""


def worker_failed(failure):
    """The WorkerFailedError of a worker's Failure, its traceback put on stdout first: stderr keeps the one line."""
    if failure.details:
        print("the traceback of the failure on the worker:\n%s" % failure.details.rstrip("\n"), flush=True)
    return WorkerFailedError(failure.text)


class WorkersBusyError(RunEndingError):
    """Workers told to stop did not, within STOP_GRACE_S: an episode that long, or a hung simulator."""


class JobDispatcher:
    """Hands jobs to whichever worker is free, so one slow episode does not stall a generation; when
    episodes are short and workers many, a job is a range of candidates (batch_size).

    Two clocks watch a worker that holds jobs (None: no limit): `silence_timeout` runs while it
    sends nothing at all, not even the heartbeat it sends every second while it steps (its host
    is unreachable, or it is stopped or stuck in C code); `job_timeout` runs while it returns no
    result although it may be stepping (an episode that never ends). Either ends the run.
    """

    def __init__(self, channel, worker_ranks, settings, job_timeout=None, silence_timeout=None, hosts=None):
        self.channel = channel
        self.settings = settings  # the run's: a message about a job names its candidates' episode seeds
        self.worker_ranks = list(worker_ranks)
        self.job_timeout = job_timeout
        self.silence_timeout = silence_timeout
        self.hosts = hosts or {}  # rank: host name
        self.waiting = collections.deque()
        self.results = []
        self.expected = self.received = self.ungiven = 0  # candidates (or evaluation episodes) in all, back, not given
        self.candidate_s = {}  # evaluation (True/False): seconds a candidate of that kind took, last measured
        self.first_round_share = None
        self.batch_limit = int(os.environ.get(BATCH_LIMIT_VARIABLE) or 2**62)  # the tests' one-candidate runs
        self.poll_pace = mpi_protocol.PollPace()  # one for every wait for results, so it follows their rate
        self.generation_state = None
        self.started_at = time.monotonic()  # when the latest start() began handing out jobs
        self.last_gather_s = 0.0  # how long the last finished generation took from start() to its last result
        self.recent_gathers_s = collections.deque(maxlen=GATHER_QUIET_HISTORY)  # the same, of the last few, if quiet
        self.resyncs = 0
        self.handout = 0  # which start() a job came from: answers to an abandoned handout are dropped
        self.held = {rank: collections.deque() for rank in self.worker_ranks}  # (handout, job) given, not yet answered
        self.last_heard = {}  # rank: when it last answered, or was given work while it held none
        self.last_message = {}  # rank: when it last sent anything (a heartbeat too), or was given work while it held none
        self.last_sent = {rank: time.monotonic() for rank in self.worker_ranks}  # rank: when it was last sent anything
        self.last_look = self.last_scan = time.monotonic()  # when the master last looked, and scanned every clock
        self.master_absent_s = 0.0  # time the master itself was not running (stopped, starved) while waiting
        # Every evaluation of the mean, in a generation or at the stop, shows its progress from here, as results come.
        self.evaluation_progress = run_log.EvaluationProgress(mpi_launch.stdout_is_a_terminal())

    def start(self, jobs, generation_state):
        """Hand out `jobs`; `generation_state` (Evolution.state(), before its ask) answers resync requests."""
        self.generation_state = generation_state
        self.handout += 1
        self.started_at = time.monotonic()
        self.poll_pace.hurried()
        self.waiting = collections.deque(jobs)
        self.ungiven = self.expected = sum(job.count for job in jobs)
        self.results = []
        self.received = 0
        self.evaluation_progress.start(sum(job.count for job in jobs if job.evaluation))
        self.first_round_share = -(-self.ungiven // len(self.worker_ranks))  # every worker's first batch alike
        for _ in range(JOBS_AHEAD_PER_WORKER):
            for rank in self.worker_ranks:
                self._give(rank)
            self.first_round_share = None

    def batch_size(self, job):
        """How many candidates of `job` the next message carries: one until this kind of job's time per
        candidate is known; then enough that handing them out keeps rank 0 busy at most MASTER_LOAD_TARGET
        of the time (several when episodes are short and workers many), but never more than an even share of
        the generation, or later of what is left to give, so every worker gets work and the tail stays short."""
        candidate_s = self.candidate_s.get(job.evaluation)
        if candidate_s is None:
            return 1
        workers = len(self.worker_ranks)
        wanted = math.ceil(workers * MESSAGE_COST_S / (MASTER_LOAD_TARGET * max(candidate_s, 1e-9)))
        share = self.first_round_share or -(-self.ungiven // workers)
        return max(1, min(wanted, share, job.count, self.batch_limit))

    def _give(self, rank):
        if self.waiting and not self.unreachable(rank, time.monotonic()):
            job, rest = self.waiting[0].split(self.batch_size(self.waiting[0]))
            if rest is None:
                self.waiting.popleft()
            else:
                self.waiting[0] = rest
            self.ungiven -= job.count
            if not self.held[rank]:
                self.last_heard[rank] = self.last_message[rank] = time.monotonic()
            self.held[rank].append((self.handout, job))
            if job.evaluation:
                self.evaluation_progress.given()
            self.channel.send(job, rank)
            self.last_sent[rank] = time.monotonic()

    def finish(self, interrupted):
        """Every job's Results (a message per batch of candidates), or None if `interrupted()` turned true first."""
        try:
            return self._gather(interrupted)
        finally:
            self.evaluation_progress.end()  # however the gather ended, before anything else is printed

    def _gather(self, interrupted):
        resyncs_before = self.resyncs
        while self.received < self.expected:
            if not self.waiting and self.poll_pace.unhurried_since is None and not self.channel.sending():
                quiet_s = min(self.recent_gathers_s) if len(self.recent_gathers_s) == GATHER_QUIET_HISTORY else 0.0
                self.poll_pace.unhurried(self.started_at, GATHER_LATENCY_SHARE, GATHER_SLEEP_MAX_S,
                                         self.last_gather_s, quiet_s, GATHER_QUIET_SLEEP_MAX_S)
            arrived = mpi_protocol.wait_for(lambda: INTERRUPTED if interrupted() else self.channel.poll(),
                                            self._check_silence, self.poll_pace)
            if arrived is INTERRUPTED:
                return None
            rank, message = arrived
            self.last_message[rank] = time.monotonic()
            if isinstance(message, mpi_protocol.Heartbeat):
                continue
            self.last_heard[rank] = self.last_message[rank]
            if isinstance(message, mpi_protocol.Failure):
                raise worker_failed(message)
            if isinstance(message, mpi_protocol.Ready):
                continue
            if isinstance(message, mpi_protocol.ResyncRequest):
                self.channel.send(mpi_protocol.Resync(message.generation, self.generation_state), rank)
                self.resyncs += 1
                continue
            handout, _ = self.held[rank].popleft()  # a worker answers its jobs in the order given
            if handout == self.handout:  # else the answer to a job of a handout interrupted() abandoned
                self.results.append(message)
                self.received += len(message.episode_rewards)
                self.candidate_s[message.evaluation] = message.rollout_s / max(1, len(message.episode_rewards))
                if message.evaluation:
                    self.evaluation_progress.add(len(message.episode_rewards))
            self._give(rank)
        self.last_gather_s = time.monotonic() - self.started_at
        if self.resyncs == resyncs_before:
            self.recent_gathers_s.append(self.last_gather_s)
        else:  # a drifting replica waited on the master's answer: no quiet stretch until the gathers are quiet again
            self.recent_gathers_s.clear()
        return self.results

    def unreachable(self, rank, now):
        """True if `rank` holds jobs and has sent nothing, not even a heartbeat, for UNREACHABLE_S: sending to a
        peer whose connection UCX has dropped can crash this process, so such a rank is sent nothing more."""
        return bool(self.held[rank]) and now - self.last_message.get(rank, now) > mpi_protocol.UNREACHABLE_S

    def unreachable_ranks(self):
        now = time.monotonic()
        return {rank for rank in self.worker_ranks if self.unreachable(rank, now)}

    def _check_silence(self):
        """Between the master's looks at its inbox: notice its own absence, and every SILENCE_CHECK_S look at
        each worker's clocks (a scan of every rank on every empty look would cost more than the looks)."""
        now = time.monotonic()
        # The master looks every few milliseconds; a longer gap means it was not running (SIGSTOP, a
        # suspended laptop, a starved core), and the workers' answers may be waiting unread: not their silence.
        gap = now - self.last_look
        self.last_look = now
        if gap > MASTER_ABSENCE_S:
            self.master_absent_s += gap
            for clock in (self.last_heard, self.last_message):
                for rank in clock:
                    clock[rank] += gap
            print("note: the master was not running for %.0f s (stopped or starved of CPU); the workers' silence "
                  "clock excludes that time" % gap, file=sys.stderr, flush=True)
        if now - self.last_scan < SILENCE_CHECK_S:
            return
        self.last_scan = now
        self.evaluation_progress.tick()  # the time left counts down between an evaluation's results too
        for rank, sent_at in self.last_sent.items():  # a worker waiting for the others hears it is not forgotten
            if now - sent_at > mpi_protocol.HEARTBEAT_S and not self.unreachable(rank, now):
                self.channel.send(mpi_protocol.Heartbeat(), rank)
                self.last_sent[rank] = now
        for rank, held in self.held.items():
            if held and self.silence_timeout is not None and now - self.last_message[rank] > self.silence_timeout:
                host = self.hosts.get(rank, "?")
                cause = ("it is stuck (stopped, or its environment hung inside C code)"
                         if host == self.hosts.get(mpi_protocol.MASTER_RANK) else  # no partition within a host
                         "the host is unreachable (a network partition or a lost node) or the rank is stuck")
                raise WorkerSilentError("rank %d on host %s has sent nothing, not even its heartbeat, for %.0f s: %s "
                                        "(--silence_timeout)" % (rank, host, now - self.last_message[rank], cause))
            if held and self.job_timeout is not None and now - self.last_heard[rank] > self.job_timeout:
                stepping = now - self.last_message[rank] < 3 * mpi_protocol.HEARTBEAT_S
                raise WorkerSilentError(
                    "rank %d has returned nothing for %.0f s in %s (%s): %s (raise --job_timeout if its episodes "
                    "take that long)" % (
                        rank, now - self.last_heard[rank], describe_job(self.settings, held[0][1]),
                        "its heartbeat says it still steps" if stepping else "not even its heartbeat",
                        "its episode may never end" if stepping else "its environment may hang"))


@dataclasses.dataclass
class GenerationSummary:
    generation: int
    fitness: np.ndarray
    steps: int  # training and evaluation
    train_steps: int
    train_steps_total: int  # over the whole run, resumes included
    episode_cap: int
    eval_rewards: Optional[np.ndarray]
    eval_score: Optional[float]
    duration_s: float
    rollout_s: float
    optimizer_s: float
    sync_s: float
    num_workers: int


@dataclasses.dataclass
class GenerationResults:
    """What a generation's results add up to, every part in candidate (or episode) order."""
    fitness: np.ndarray
    train_steps: int
    eval_steps: int
    episode_cap: int
    eval_rewards: Optional[np.ndarray]
    observation_stats: object  # model.ObservationStats, or None when observations are not normalised


def summarise(settings, results):
    """Fitness per candidate, the evaluation and the observation statistics from a generation's results."""
    episode_rewards = np.empty((settings.popsize, settings.num_episode))
    train_steps = np.zeros(settings.popsize, dtype=np.int64)
    stats_by_candidate = {}
    for result in results:
        if result.evaluation:
            continue
        end = result.index + len(result.episode_rewards)
        episode_rewards[result.index:end] = result.episode_rewards
        train_steps[result.index:end] = result.steps
        if result.observation_stats is not None:
            # None for a candidate whose physics went NaN: its observations are not counted
            stats_by_candidate.update((index, stats) for index, stats in enumerate(result.observation_stats, result.index)
                                      if stats is not None)
    # Row by row, as np.mean and np.min of each candidate's own rewards would give.
    fitness = episode_rewards.min(axis=1) if settings.batch_mode == "min" else episode_rewards.mean(axis=1)
    if not np.isfinite(fitness).any():
        print("warning: every candidate of this generation gave non-finite rewards; the distribution is left as "
              "it was", file=sys.stderr, flush=True)
    elif not np.isfinite(fitness).all():
        print("warning: %d candidate(s) of this generation gave non-finite rewards; they rank last"
              % np.count_nonzero(~np.isfinite(fitness)), file=sys.stderr, flush=True)
    mean_episode_steps = train_steps.sum() / (settings.popsize * settings.num_episode)
    episode_cap = 2 * int(mean_episode_steps + 1.0) if settings.cap_time else -1
    observation_stats = None
    for index in sorted(stats_by_candidate):  # a fixed order, so the sums are the same for every layout
        if observation_stats is None:
            observation_stats = model_module().ObservationStats(stats_by_candidate[index].total.size)
        observation_stats.add(stats_by_candidate[index])
    eval_steps = sum(sum(result.steps) for result in results if result.evaluation)
    return GenerationResults(fitness, int(train_steps.sum()), eval_steps, episode_cap, evaluation_rewards(results),
                             observation_stats)


def evaluation_rewards(results):
    """The evaluation episodes' rewards by episode index (whatever order they arrived in), or None if none."""
    rewards = {}
    for result in results:
        if result.evaluation:
            rewards.update(enumerate((episode[0] for episode in result.episode_rewards), result.index))
    return np.array([rewards[index] for index in sorted(rewards)]) if rewards else None


def package_versions():
    """The versions a run's results depend on, for its files' meta block."""
    versions = {"python": platform.python_version()}
    for package in ("numpy", "cma", "gymnasium", "pybullet", "Box2D", "mpi4py"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = None
    return versions


class RunRecord:
    """The master's account of a run: a named row per generation and per evaluation, handed to the
    sinks (run_log.py) as it comes, and the files in log/ with the checkpoint that restores it."""

    # The order of .hist.json's and .log.json's columns (estool's readers go by position).
    HISTORY_COLUMNS = ("generation", "elapsed_s", "fitness_mean", "fitness_min", "fitness_max", "fitness_std",
                       "sigma", "steps", "steps_per_s", "episode_cap", "eval_score", "best_eval_score",
                       "duration_s", "optimizer_s", "sync_s", "worker_busy", "train_steps", "train_steps_total")
    EVALUATION_COLUMNS = ("generation", "elapsed_s", "eval_score", "eval_std", "eval_min", "eval_max",
                          "episodes", "best_eval_score", "best_eval_generation", "at_stop")

    def __init__(self, settings, game):
        self.settings = settings
        self.game = game
        self.paths = run_files.run_paths(settings.log_dir, settings.run_name)
        self.history_rows = []  # dicts keyed by HISTORY_COLUMNS
        self.evaluation_rows = []  # dicts keyed by EVALUATION_COLUMNS
        self.elapsed_before_s = 0.0
        self.train_steps_total = 0  # counted as generations conclude, a row ahead of history_rows while one is pending
        # The mean evaluated when a run stopped (evaluate_at_stop), if it beat every evaluation of the
        # run: kept here, not in the replicated Evolution, so a stop changes nothing a resume continues.
        self.best_at_stop = None
        self.sinks = []
        # How many rows .hist.json and .log.json hold, and when each was last rewritten: rewriting a whole table
        # every generation would cost O(run length) a generation, so during a run .hist.json is rewritten once
        # 2% more rows have come and TABLE_REWRITE_INTERVAL_S has passed (and at every stop).
        self.rows_written = {"history": 0, "evaluations": 0}
        self.rewritten_at = {"history": -math.inf, "evaluations": -math.inf}
        self.row_texts = {"history": [], "evaluations": []}  # (row, its positional JSON) of the rows made JSON so far
        self.best_written = None  # (score, generation) of the .best.json on disk
        self.current_written = None  # the generation of the NAME.json on disk
        self.saved_evolution = None  # Evolution.state() of the last save
        self.saved_generations = 0  # generations the checkpoint on disk holds
        self.resumed_at = []  # the generation each resume (by hand or --restarts) started from
        self.synced_at = -math.inf  # when the journal and checkpoint were last synced to disk
        self.aside_directory = run_files.aside_path(settings.log_dir, settings.run_name)  # --fresh
        # Rows are appended through one descriptor, so a link put at the journal's path is never written through.
        self.journal = run_files.LineAppender(self.paths["journal"])
        self.versions = package_versions()
        self._as_dicts = (None, None, None)  # (the Settings, it as a dict, the game as a dict)

    def replaceable_places(self):
        """Every file the run writes, each with its name in the directory --fresh sets the old ones aside in."""
        places = {path: os.path.basename(path) for path in list(self.paths.values()) + [
            legacy_checkpoint_path(self.settings)]}
        places.update(run_log.sink_paths(self.settings))
        return places

    def open_sinks(self, loggers):
        self.sinks = run_log.open_sinks(
            loggers, self.settings, {"generation": self.HISTORY_COLUMNS, "evaluation": self.EVALUATION_COLUMNS},
            {"generation": self.history_rows, "evaluation": self.evaluation_rows}, len(self.history_rows))

    def close_sinks(self):
        for sink in self.sinks:
            sink.close()
        self.sinks = []

    def restore(self, saved):
        """Take a checkpoint's rows (positional lists in checkpoints older than named rows); the training
        steps so far are the last row's total (0 for rows older than that column)."""
        self.saved_generations = len(saved["history_rows"])
        self.resumed_at = [generation for generation in saved.get("resumed_at", []) if isinstance(generation, int)] + [
            len(saved["history_rows"])]
        self.history_rows = [named_row(self.HISTORY_COLUMNS, row) for row in saved["history_rows"]]
        self.evaluation_rows = [dict(named_row(self.EVALUATION_COLUMNS, row), at_stop=bool(named_row(
            self.EVALUATION_COLUMNS, row)["at_stop"])) for row in saved["evaluation_rows"]]
        self.elapsed_before_s = saved["elapsed_s"]
        self.best_at_stop = saved.get("best_at_stop")
        self.train_steps_total = (self.history_rows[-1]["train_steps_total"] or 0) if self.history_rows else 0

    def settings_and_game_dicts(self):
        """The run's settings and its game as dicts, built once per Settings (every save writes them)."""
        if self._as_dicts[0] is not self.settings:
            self._as_dicts = (self.settings, dataclasses.asdict(self.settings), dataclasses.asdict(self.game))
        return self._as_dicts[1:]

    def describe(self, evolution):
        settings, game = self.settings_and_game_dicts()
        return {
            "run": self.settings.run_name,
            "game": game,
            "param_count": self.game.param_count,
            "settings": settings,
            "generations_completed": evolution.generation,
            "resumed_at": list(self.resumed_at),
            "versions": self.versions,
            "written_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }

    def best(self, evolution):
        """(score, params, generation, normalization) of the best evaluated mean, or None."""
        best = None
        if evolution.best_eval_params is not None:
            best = (evolution.best_eval_score, evolution.best_eval_params, evolution.best_eval_generation,
                    evolution.best_eval_normalization)
        if self.best_at_stop is not None and (best is None or self.best_at_stop["score"] > best[0]):
            normalization = self.best_at_stop["observation_normalization"]
            best = (self.best_at_stop["score"], np.asarray(self.best_at_stop["params"]), self.best_at_stop["generation"],
                    None if normalization is None else model_module().ObservationNormalization.from_json(
                        normalization, self.game.input_size, "the checkpoint"))
        return best

    def _add_evaluation(self, generation, elapsed_s, eval_rewards, evolution, at_stop):
        best = self.best(evolution)
        row = {"generation": generation, "elapsed_s": elapsed_s, "eval_score": float(np.mean(eval_rewards)),
               "eval_std": float(np.std(eval_rewards)), "eval_min": float(np.min(eval_rewards)),
               "eval_max": float(np.max(eval_rewards)), "episodes": len(eval_rewards),
               "best_eval_score": None if best is None else best[0],
               "best_eval_generation": None if best is None else best[2], "at_stop": at_stop}
        self.evaluation_rows.append(row)
        self.journal.append(run_files.json_line({"evaluation": row}))
        for sink in self.sinks:
            sink.add_evaluation(row)

    def add(self, summary, evolution, elapsed_s):
        fitness = summary.fitness
        if summary.eval_rewards is not None:
            self._add_evaluation(summary.generation, elapsed_s, summary.eval_rewards, evolution, at_stop=False)
        finite = fitness[np.isfinite(fitness)] if np.isfinite(fitness).any() else np.array([math.nan])
        row = {"generation": summary.generation, "elapsed_s": elapsed_s, "fitness_mean": float(np.mean(finite)),
               "fitness_min": float(np.min(finite)), "fitness_max": float(np.max(finite)),
               "fitness_std": float(np.std(finite)), "sigma": float(evolution.optimizer.rms_stdev()),
               "steps": summary.steps, "steps_per_s": summary.steps / max(summary.duration_s, 1e-9),
               "episode_cap": summary.episode_cap, "eval_score": summary.eval_score,
               # The replicated state's best, which a stop's evaluation (best_at_stop) leaves alone.
               "best_eval_score": evolution.best_eval_score, "duration_s": summary.duration_s,
               "optimizer_s": summary.optimizer_s, "sync_s": summary.sync_s,
               "worker_busy": summary.rollout_s / (summary.num_workers * max(summary.duration_s, 1e-9)),
               "train_steps": summary.train_steps, "train_steps_total": summary.train_steps_total}
        self.history_rows.append(row)
        self.journal.append(run_files.json_line({"generation": row}))
        for sink in self.sinks:
            sink.add_generation(row)

    def add_stop_evaluation(self, evolution, eval_rewards, elapsed_s):
        """The mean after the last generation, evaluated as the run stops (as generation `evolution.generation`
        would have evaluated it); it becomes the best file's if it beats every evaluation so far."""
        score = float(np.mean(eval_rewards))
        best = self.best(evolution)
        if math.isfinite(score) and (best is None or score > best[0]):
            self.best_at_stop = {"score": score, "params": np.array(evolution.optimizer.current_param(), dtype=np.float64),
                                 "generation": evolution.generation,
                                 "observation_normalization": normalization_json(evolution.observation_normalization())}
        self._add_evaluation(evolution.generation, elapsed_s, eval_rewards, evolution, at_stop=True)

    def rewrite_journal(self):
        """The journal made exactly the rows the run has (a resumed run drops any a kill left past its checkpoint),
        and opened for the rows to come: the rename put a new file at its path."""
        self.journal.close()
        run_files.write_json_lines(self.paths["journal"], [{"evaluation": row} for row in self.evaluation_rows] +
                                   [{"generation": row} for row in self.history_rows])
        self.journal.reopen()

    def save(self, evolution, evolution_state, elapsed_s):
        """Checkpoint first: with the journal's rows (appended as they came) it alone restores a run, and
        every JSON can be rebuilt from them. Its size does not grow with the run's length."""
        self.saved_evolution = evolution_state
        # A kill loses nothing written; a power cut may lose what was not synced: the journal and the checkpoint
        # are synced (in that order) once a second, not every generation, whose own cost may be milliseconds.
        sync = time.monotonic() - self.synced_at >= SYNC_INTERVAL_S
        if sync:
            self.journal.sync()
            self.synced_at = time.monotonic()
        run_files.write_checkpoint(self.paths["checkpoint"], sync=sync, checkpoint={
            "settings": self.settings_and_game_dicts()[0], "evolution": evolution_state,
            "rows": {"history": len(self.history_rows), "evaluations": len(self.evaluation_rows)},
            "elapsed_s": elapsed_s, "best_at_stop": self.best_at_stop, "resumed_at": self.resumed_at})
        self.saved_generations = evolution.generation
        meta = self.describe(evolution)
        network = config.network_of(self.game)
        # The JSON files are rebuilt from the checkpoint and journal by any save: none of them is synced.
        self.write_current(evolution, meta)
        best = self.best(evolution)
        if best is not None and (best[0], best[2]) != self.best_written:
            score, params, generation, normalization = best
            self.best_written = (score, generation)
            run_files.write_json(self.paths["best"], sync=False, document={
                "meta": meta, "params": params, "score": score, "generation": generation, "network": network,
                "observation_normalization": normalization_json(normalization),
                "note": "params is the mean evaluated best over %d fresh episodes (the mean generation %d sampled "
                        "around)" % (self.settings.eval_episodes, generation)})
        self.write_tables(evolution, meta, everything=False)

    def write_current(self, evolution, meta=None):
        """NAME.json, the mean the last save holds, unless it is the one on disk: after every generation, so a
        run killed at any moment leaves the mean its checkpoint holds (the launcher's message names this file)."""
        if self.current_written == evolution.generation:
            return
        run_files.write_json(self.paths["current"], sync=False, document={
            "meta": meta or self.describe(evolution), "params": evolution.optimizer.current_param(),
            "generation": evolution.generation, "network": config.network_of(self.game),
            "observation_normalization": normalization_json(evolution.observation_normalization()),
            "note": "params is the distribution mean after generation %d" % (evolution.generation - 1)})
        self.current_written = evolution.generation

    def write_tables(self, evolution, meta=None, everything=True):
        """.hist.json and .log.json: when they lack a row (`everything`), else when enough new rows have come
        and the last rewrite is TABLE_REWRITE_INTERVAL_S old."""
        meta = meta or self.describe(evolution)
        now = time.monotonic()
        for role, columns, rows, due in (
                ("history", self.HISTORY_COLUMNS, self.history_rows, max(1, len(self.history_rows) // 50)),
                ("evaluations", self.EVALUATION_COLUMNS, self.evaluation_rows, 1)):
            new_rows = len(rows) - self.rows_written[role]
            if everything:
                wanted = new_rows >= 1
            else:
                wanted = new_rows >= due and now - self.rewritten_at[role] >= TABLE_REWRITE_INTERVAL_S
            if wanted or not os.path.exists(self.paths[role]):
                texts = self.row_texts[role]
                if len(texts) > len(rows) or (texts and texts[-1][0] is not rows[len(texts) - 1]):
                    texts.clear()  # the rows were replaced (a resume): their texts are made again
                texts.extend((row, run_files.json_line(positional_rows(columns, [row])[0])) for row in rows[len(texts):])
                # Each row is made JSON once, so a rewrite costs a join, not the serialising of every row.
                run_files.write_atomically(self.paths[role], ('{"meta":%s,"columns":%s,"rows":[%s]}' % (
                    run_files.json_line(meta), run_files.json_line(list(columns)),
                    ",".join(text for _, text in texts))).encode("utf-8"), sync=False)
                self.rows_written[role] = len(rows)
                self.rewritten_at[role] = now


def named_row(columns, row):
    """A row as a dict keyed by `columns`; a positional list (older checkpoints) is zipped, missing columns None."""
    if isinstance(row, dict):
        return {column: row.get(column) for column in columns}
    return {column: row[index] if index < len(row) else None for index, column in enumerate(columns)}


def positional_rows(columns, rows):
    """Named rows as the lists .hist.json and .log.json hold, in `columns`' order."""
    return [[row.get(column) for column in columns] for row in rows]


def normalization_json(normalization):
    return None if normalization is None else normalization.to_json()


def stop_reason(settings, evolution, last_eval_score, invocation_elapsed_s, train_steps_total):
    if settings.target is not None and last_eval_score is not None and last_eval_score >= settings.target:
        return "evaluation %.2f reached the target %.2f" % (last_eval_score, settings.target)
    if settings.generations is not None and evolution.generation >= settings.generations:
        return "completed %d generations" % evolution.generation
    if settings.steps is not None and train_steps_total >= settings.steps:
        return "%d training steps taken (--steps %d)" % (train_steps_total, settings.steps)
    if settings.time_limit is not None and invocation_elapsed_s >= settings.time_limit:
        return "time limit of %ss reached" % settings.time_limit
    return None


def run_master(channel, settings, game, names_given=frozenset(), hosts=None):
    """Run the generation loop; `names_given` are the settings the command line spelled out, `hosts`
    the host of each rank."""
    interrupted = []
    for signum in mpi_launch.STOP_SIGNALS:
        signal.signal(signum, lambda number, _frame: interrupted.append(number))

    record = RunRecord(settings, game)
    if settings.resume:
        command_settings, (settings, game, evolution, saved) = settings, load_resume_point(
            record.paths["checkpoint"], settings)
        for note in ignored_on_resume(command_settings, settings, set(names_given)):
            print(note, flush=True)
        record.settings = settings
        record.restore(saved)
        print("resuming %s after generation %d" % (settings.run_name, evolution.generation - 1), flush=True)
    else:
        evolution = new_evolution(settings, game)
        # --fresh: no file of the old run may pass for the new one's, and none is lost before the new run
        # has a generation on disk: they wait in NAME.replaced/ until then.
        if run_files.set_aside(record.replaceable_places(), record.aside_directory):
            print("--fresh: the old run's files are in %s until this run saves its first generation"
                  % record.aside_directory, flush=True)
    run_files.remove_unfinished_writes(record.paths.values())  # left by a run killed while saving
    with log_writes(record):
        record.rewrite_journal()  # the rows the run has, none past its checkpoint (none at all for a new run)

    worker_ranks = range(1, channel.size)
    channel.send_to_each(mpi_protocol.Start(settings, evolution.state()), worker_ranks)
    print("%s: %s, %d parameters, population %d, %d workers, %d episode(s) per fitness, logs in %s"
          % (settings.run_name, settings.optimizer, game.param_count, settings.popsize,
             len(worker_ranks), settings.num_episode, settings.log_dir), flush=True)
    record.open_sinks(settings.logger)
    try:
        dispatcher = JobDispatcher(channel, worker_ranks, settings, settings.job_timeout or None,
                                   settings.silence_timeout or None, hosts)
        try:
            reason = run_generations(channel, settings, record, evolution, dispatcher, interrupted)
        except RunEndingError as error:
            if evolution.generation > 0 and not os.path.exists(record.paths["best"]):
                print("note: no %s was written; `--resume --generations %d` continues the run and evaluates the "
                      "mean when it stops" % (record.paths["best"], evolution.generation + 1), flush=True)
            if isinstance(error, LogWriteError):
                raise
            try:
                record.write_tables(evolution)  # every row the journal has, for whoever looks next
            except OSError:
                pass
            saved = ("generation %d is saved in %s; continue with --resume" % (
                record.saved_generations - 1, record.paths["current"]) if record.saved_generations else
                "no generation was saved")
            raise type(error)("%s; %s" % (error, saved)) from None
        if dispatcher.resyncs:
            print("resynchronised a worker's optimizer replica %d time(s): its numpy/BLAS results differ from rank 0's"
                  % dispatcher.resyncs, flush=True)
        unreachable = dispatcher.unreachable_ranks()
        if evolution.generation > 0:
            if unreachable:
                print("note: no evaluation at the stop: %s silent" % describe_ranks(unreachable, hosts), flush=True)
            elif needs_stop_evaluation(record, evolution):
                evaluate_at_stop(settings, record, evolution, dispatcher, interrupted)
            with log_writes(record):
                record.write_tables(evolution)
                record.journal.sync()  # a clean stop leaves everything on disk: the rows, then the checkpoint
                run_files.sync_file(record.paths["checkpoint"])
            print("stopped: %s; generation %d is saved in %s (continue with --resume)"
                  % (reason, evolution.generation - 1, record.paths["current"]), flush=True)
        else:
            if not settings.resume and run_files.put_back(record.replaceable_places(), record.aside_directory):
                print("the old run's files are back in %s" % settings.log_dir, flush=True)
            print("stopped: %s before any generation completed" % reason, flush=True)
    finally:
        record.close_sinks()
        record.journal.close()
    if unreachable:
        # No handshake with a rank that cannot hear it (and a send to it may crash this process): the job ends here.
        print("error: %s silent for %.0f s or more, so the job is ended rather than stopped: everything is saved; "
              "continue with --resume once every host is back" % (
                  describe_ranks(unreachable, hosts), mpi_protocol.UNREACHABLE_S), file=sys.stderr, flush=True)
        channel.abort(1)
    stop_workers(channel, reason)
    return 0


def describe_ranks(ranks, hosts):
    """`rank 3 on host h2 is`, `ranks 3 on host h2, 4 on host h3 are`."""
    hosts = hosts or {}
    named = ", ".join("%d on host %s" % (rank, hosts.get(rank, "?")) for rank in sorted(ranks))
    return "rank%s %s %s" % ("s" if len(ranks) > 1 else "", named, "are" if len(ranks) > 1 else "is")


def run_generations(channel, settings, record, evolution, dispatcher, interrupted):
    """Generations until a stop; every concluded generation is on disk when this returns. Returns why it stopped."""
    worker_ranks = dispatcher.worker_ranks
    started_at = time.monotonic()
    pending_summary = None
    previous_conclude_s = 0.0
    reason = stop_reason(settings, evolution, None, 0.0, record.train_steps_total)
    while reason is None:
        generation_started_at = time.monotonic()
        # The state between generations, before this generation's ask: the checkpoint of the
        # last generation and the answer to a worker whose replica disagrees.
        generation_state = evolution.state()
        ask_started_at = time.monotonic()
        evolution.candidates()
        ask_s = time.monotonic() - ask_started_at
        dispatcher.start(plan_jobs(settings, evolution), generation_state)
        if pending_summary is not None:  # recorded while the workers roll out
            finish_generation(record, evolution, generation_state, pending_summary, started_at)
            pending_summary = None
        results = dispatcher.finish(lambda: bool(interrupted))
        if results is None:
            reason = "interrupted by signal %d" % interrupted[0]
            break
        results_done_at = time.monotonic()
        outcome = summarise(settings, results)
        fitness, episode_cap, eval_rewards = outcome.fitness, outcome.episode_cap, outcome.eval_rewards
        eval_score = float(np.mean(eval_rewards)) if eval_rewards is not None else None
        conclude = mpi_protocol.Conclude(evolution.generation, fitness, eval_score, episode_cap,
                                         outcome.observation_stats)
        channel.send_to_each(conclude, worker_ranks)
        # The generation's synchronisation: the master until the Conclude left, then each worker
        # until its next job started (its replica's update, the next jobs' arrival).
        sync_s = previous_conclude_s + sum(result.setup_s for result in results) / len(worker_ranks)
        previous_conclude_s = time.monotonic() - results_done_at
        generation = evolution.generation
        optimizer_started_at = time.monotonic()
        evolution.conclude(fitness, eval_score, episode_cap, settings.retrain, outcome.observation_stats)
        record.train_steps_total += outcome.train_steps
        finished_at = time.monotonic()
        duration_s = finished_at - generation_started_at
        pending_summary = GenerationSummary(
            generation, fitness, outcome.train_steps + outcome.eval_steps, outcome.train_steps,
            record.train_steps_total, episode_cap, eval_rewards, eval_score, duration_s,
            rollout_s=sum(result.rollout_s for result in results),
            optimizer_s=finished_at - optimizer_started_at + ask_s, sync_s=sync_s, num_workers=len(worker_ranks))
        reason = stop_reason(settings, evolution, eval_score, time.monotonic() - started_at, record.train_steps_total)
    if pending_summary is not None:
        finish_generation(record, evolution, evolution.state(),
                          pending_summary, started_at)
    return reason


def finish_generation(record, evolution, evolution_state, summary, started_at):
    """Record and checkpoint a concluded generation; `evolution_state` is its state before the next ask."""
    elapsed_s = record.elapsed_before_s + time.monotonic() - started_at
    with log_writes(record):
        record.add(summary, evolution, elapsed_s)
        record.save(evolution, evolution_state, elapsed_s)
    run_files.remove_aside(record.aside_directory)  # --fresh: the new run is on disk, the old one can go


class LogWriteError(RunEndingError):
    """A file in log/ could not be written (a full disk, most often); what is on disk is whole."""


@contextlib.contextmanager
def log_writes(record):
    """Turn a failed write in log/ into one line: which directory, why, what is safe on disk, how to go on."""
    try:
        yield
    except OSError as error:
        saved = record.saved_generations
        raise LogWriteError("cannot write %s in %s (%s): %s; once there is room, continue with --resume" % (
            os.path.basename(error.filename or "a file"), record.settings.log_dir, error.strerror or error,
            "generation %d is safely on disk" % (saved - 1) if saved else "no generation is on disk yet")) from None


def needs_stop_evaluation(record, evolution):
    """True unless the mean the run stops with has been evaluated: by the last generation, or by an earlier stop."""
    if record.history_rows and record.history_rows[-1]["eval_score"] is not None:
        return False
    last = record.evaluation_rows[-1] if record.evaluation_rows else None
    return not (last is not None and last["at_stop"] and last["generation"] == evolution.generation)


def evaluate_at_stop(settings, record, evolution, dispatcher, interrupted):
    """Evaluate the mean the run stops with (--eval_episodes fresh episodes), so every run that completed a
    generation leaves a best file; a further Ctrl-C (or SIGTERM) skips it."""
    signals_before = len(interrupted)
    # The state saved last: an interrupted generation has asked the optimizer since, which a checkpoint must not hold.
    state = record.saved_evolution
    print("evaluating the mean over %d fresh episodes before stopping (Ctrl-C again skips this)"
          % settings.eval_episodes, flush=True)
    started_at = time.monotonic()
    dispatcher.start([evaluation_job(settings, evolution.generation, evolution.state_digest())], state)
    results = dispatcher.finish(lambda: len(interrupted) > signals_before)
    if results is None:
        print("skipped the evaluation at the stop", flush=True)
        return
    elapsed_s = record.history_rows[-1]["elapsed_s"] + time.monotonic() - started_at
    with log_writes(record):
        record.add_stop_evaluation(evolution, evaluation_rewards(results), elapsed_s)
        record.save(evolution, state, record.history_rows[-1]["elapsed_s"])


# --------------------------------------------------------------------------- worker


def run_worker(channel):
    # pybullet prints from C to stdout when it connects; keep the master's log clean.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    mpi_launch.leave_stop_signals_to_the_master()

    _, start = channel.receive(mpi_protocol.MASTER_RANK)
    if isinstance(start, mpi_protocol.Stop):
        channel.send(mpi_protocol.Stop("stopped"), mpi_protocol.MASTER_RANK)
        channel.flush()
        return 0
    settings = start.settings
    with config.silenced_stdout(descriptors=(2,)):  # pybullet's build-time banner, once per rank
        import model

        game = game_of(settings)
        policy = model.make_model(game)
        env = model.make_env(game)
    evolution = Evolution.from_state(settings, game, start.evolution_state)
    if os.environ.get(PERTURB_REPLICA_VARIABLE) == str(channel.rank):  # fault injection for the tests
        evolution.optimizer.set_mu(evolution.optimizer.current_param() + 1e-9)
    channel.send(mpi_protocol.Ready(), mpi_protocol.MASTER_RANK)
    inbox = collections.deque()
    concluded_at = None  # when the last Conclude arrived, until the next job starts

    def check_master_heard():
        if settings.silence_timeout and time.monotonic() - channel.last_received_at > settings.silence_timeout:
            # The master (or the way to it) is gone: a rank cut off from it must not run on forever.
            os.write(2, ("error: rank %d on host %s has heard nothing from the master for %.0f s: it is unreachable "
                         "or gone; ending this rank\n" % (channel.rank, platform.node(), settings.silence_timeout)
                         ).encode())
            mpi_launch.ending_on_purpose()
            os._exit(1)

    looked_at = [time.monotonic()]  # when heartbeat last looked for a Stop

    def heartbeat():
        """After every env step: say this rank is alive, and give up the job once a Stop has come."""
        now = time.monotonic()
        if now - channel.last_sent_at > mpi_protocol.HEARTBEAT_S:
            channel.send(mpi_protocol.Heartbeat(), mpi_protocol.MASTER_RANK)
        if now - looked_at[0] > STOP_LOOK_S:  # a slow env's episode may last minutes: a stop must not wait for it
            looked_at[0] = now
            take_from_master(channel, inbox)
            if any(isinstance(message, mpi_protocol.Stop) for message in inbox):
                raise StopArrived()

    def next_message():
        # Everything that has arrived first, so a Stop behind queued jobs is seen before they run.
        take_from_master(channel, inbox)
        stops = [message for message in inbox if isinstance(message, mpi_protocol.Stop)]
        return stops[0] if stops else inbox.popleft() if inbox else None

    while True:
        message = mpi_protocol.wait_for(next_message, check_master_heard)
        if isinstance(message, mpi_protocol.Stop):
            break
        if isinstance(message, mpi_protocol.Conclude):
            concluded_at = time.perf_counter()
            evolution.conclude(message.fitness, message.eval_score, message.episode_cap, settings.retrain,
                               message.observation_stats)
            continue
        if evolution.state_digest() != message.state_digest:
            resynchronised = resynchronise(channel, settings, game, message, inbox, check_master_heard)
            if resynchronised is None:
                break  # the master stopped the run meanwhile
            evolution = resynchronised
        setup_s = 0.0 if concluded_at is None else time.perf_counter() - concluded_at
        concluded_at = None
        try:
            result = run_job(channel.rank, settings, game, evolution, policy, env, message, setup_s, heartbeat)
        except StopArrived:
            break  # the master drops results once it has said stop: the episode is left unfinished
        channel.send(result, mpi_protocol.MASTER_RANK)
    env.close()
    channel.send(mpi_protocol.Stop("stopped"), mpi_protocol.MASTER_RANK)
    channel.flush()
    return 0


def take_from_master(channel, inbox):
    """Append to `inbox`, in order, every message the master sent that has arrived. Its Heartbeats are not
    kept: that the master is there is all they say, and receiving one has already restarted the silence clock."""
    arrived = channel.poll(mpi_protocol.MASTER_RANK)
    while arrived is not None:
        if not isinstance(arrived[1], mpi_protocol.Heartbeat):
            inbox.append(arrived[1])
        arrived = channel.poll(mpi_protocol.MASTER_RANK)


def resynchronise(channel, settings, game, job, inbox, check_master_heard):
    """The master's replica for `job`'s generation, or None if the run stops first (the Stop stays in `inbox`
    for the worker's loop). Jobs that arrive meanwhile wait in `inbox` behind it."""
    time.sleep(float(os.environ.get(RESYNC_DELAY_VARIABLE) or 0))  # fault injection for the tests
    channel.send(mpi_protocol.ResyncRequest(job.generation), mpi_protocol.MASTER_RANK)

    def answer():
        take_from_master(channel, inbox)
        return next((message for message in inbox if isinstance(message, (mpi_protocol.Resync, mpi_protocol.Stop))),
                    None)

    message = mpi_protocol.wait_for(answer, check_master_heard)
    if isinstance(message, mpi_protocol.Stop):
        return None
    inbox.remove(message)
    evolution = Evolution.from_state(settings, game, message.evolution_state)
    if evolution.state_digest() != job.state_digest:
        raise RuntimeError("rank %d cannot reproduce the master's candidates of generation %d even from its state"
                           % (channel.rank, job.generation))
    return evolution


def run_job(rank, settings, game, evolution, policy, env, job, setup_s, heartbeat=None):
    """The episodes of a job's candidates, one after another. Training episodes gather observation
    statistics and score the shaped reward (--remove_alive_bonus, --fall_penalty, --progress_weight,
    capped at --train_max_steps); evaluations score the env's own reward over its whole episode.
    `heartbeat` is called after every step (it tells the master this rank is alive, and raises StopArrived once the
    master has said stop)."""
    import model

    started_at = time.perf_counter()
    training = not job.evaluation
    policy.set_observation_normalization(evolution.observation_normalization())
    max_len, shaping = job.max_len, {}
    if training:  # what is done to a reward before it becomes fitness: here, and in model.simulate
        shaping = {"reward_offset": game.alive_bonus * settings.remove_alive_bonus,
                   "fall_penalty": settings.fall_penalty,
                   "progress_weight": training_progress_weight(settings, job.generation)}
        cap = training_max_steps(settings, job.generation)
        if cap:
            max_len = cap if max_len <= 0 else min(max_len, cap)
    rewards, steps, stats = [], [], []
    for index in range(job.index, job.index + job.count):
        observation_stats = model.ObservationStats(game.input_size) if training and settings.obs_norm else None
        try:
            policy.set_model_params(evolution.params_for(job, index))
            episode_rewards, episode_steps = model.simulate(
                policy, env, num_episode=job.num_episode, seed=candidate_seed(settings, job, index),
                train_mode=training, max_len=max_len, observation_stats=observation_stats, step_callback=heartbeat,
                **shaping)
        except StopArrived:
            raise  # no failure of the candidate: the worker's heartbeat saw the master's Stop
        except model.NonFiniteError:
            # A candidate that drives the physics to NaN is a bad candidate, not a broken run: it ranks last.
            episode_rewards, episode_steps, observation_stats = [math.nan] * job.num_episode, [0], None
        except Exception as error:
            raise RolloutError("rank %d failed in %s: %s: %s" % (
                rank, describe_job(settings, dataclasses.replace(job, index=index, count=1)), type(error).__name__,
                error)) from error
        rewards.append(tuple(float(reward) for reward in episode_rewards))
        steps.append(int(sum(episode_steps)))
        stats.append(observation_stats)
    return mpi_protocol.Result(job.generation, job.index, job.evaluation, tuple(rewards), tuple(steps),
                               time.perf_counter() - started_at, setup_s,
                               tuple(stats) if training and settings.obs_norm else None)


def shaping_schedule_fraction(settings, generation):
    """How far the shaping's schedule has moved at `generation`: 0 up to --progress_anneal_start, 1 from
    --progress_anneal_end, linear between; a function of the generation only, so every rank and layout agree."""
    start, end = settings.progress_anneal_start, settings.progress_anneal_end
    return 1.0 if generation >= end else 0.0 if generation <= start else (generation - start) / (end - start)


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


class RolloutError(RuntimeError):
    """An environment or policy failed on a worker; the message names rank, game and seed."""


class StopArrived(Exception):
    """Raised between two env steps of a worker's job when the master's Stop is in its inbox: the job is given up."""


def describe_job(settings, job):
    """`bullet_ant, generation 4, candidate 7, episode seed 123` (`candidates 4-7, episode seeds ...` for a
    batch): what a failure message names."""
    with config.silenced_stdout(descriptors=(2,)):  # pybullet's banner, should model load it first here
        import model
    seeds = [model.episode_seed(candidate_seed(settings, job, index), episode)
             for index in range(job.index, job.index + job.count) for episode in range(job.num_episode)]
    kind = "evaluation episode" if job.evaluation else "candidate"
    which = ("%s %d" % (kind, job.index) if job.count == 1 else
             "%ss %d-%d" % (kind, job.index, job.index + job.count - 1))
    return "%s, generation %d, %s, episode seed%s %s" % (settings.game, job.generation, which,
                                                          "s" if len(seeds) > 1 else "", ", ".join(map(str, seeds)))


# --------------------------------------------------------------------------- entry


def main(argv=None):
    """The launcher (`python train.py ...`: start the ranks under mpiexec, and after a failure say which rank on
    which host died, what is saved and what continues; --restarts: continue by itself), or a rank."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not mpi_launch.needs_launch():
        return run_rank(argv)
    script = sys.argv[0] if sys.argv and os.path.basename(sys.argv[0]) == "train.py" else "train.py"
    command, restarted = argv, 0
    try:
        settings = parse_settings(argv)
        check_settings(settings)
        check_ranks_fit(settings)
        paths = run_files.run_paths(settings.log_dir, settings.run_name)
        while True:
            outcome = mpi_launch.LaunchOutcome()
            status = mpi_launch.run_under_mpiexec(settings.num_worker + 1,
                                                  [sys.executable, os.path.abspath(__file__)] + command,
                                                  hostfile=settings.hostfile, outcome=outcome)
            if status in (0, 2) and not outcome.gone:  # done, or a usage error the master put in one line
                return status
            saved = mpi_launch.saved_generations(paths["checkpoint"])
            if outcome.interrupted:  # the user's stop ended the job: mpiexec ended the other ranks, none died
                if not outcome.stop_said:  # rank 0 said nothing (a second Ctrl-C while starting)
                    print("stopped: interrupted; %s" % saved_and_next(paths, argv, script, saved), file=sys.stderr,
                          flush=True)
                return 128 + signal.SIGINT
            why = outcome.died() or ("the MPI job failed (mpiexec status %d%s)" % (
                status, "; %s" % outcome.hydra_exit if outcome.hydra_exit else ""))
            if saved and restarted < settings.restarts:
                restarted += 1
                command = mpi_launch.resume_arguments(argv)
                print("restart %d of %d: %s; resuming after generation %d: %s" % (
                    restarted, settings.restarts, why, saved - 1, mpi_launch.continue_command(argv, script)),
                    file=sys.stderr, flush=True)
                continue
            if outcome.died() or not outcome.errors:  # else the master's own error line said what is saved
                print("error: %s; %s" % (why, saved_and_next(paths, argv, script, saved)), file=sys.stderr, flush=True)
            return status
    except (UsageError, mpi_launch.LaunchError) as error:
        print("error: %s" % cli.shortened(str(error)), file=sys.stderr)  # bounded, whatever a message quoted
        return 2
    except KeyboardInterrupt:
        print("stopped: interrupted while starting, before any generation", file=sys.stderr)
        return 130


def saved_and_next(paths, argv, script, saved):
    """What a run that ended before its time left on disk and the command that goes on from there; `saved`, the
    generations in its checkpoint."""
    if not saved:
        return "no generation was saved; start again with: %s" % mpi_launch.continue_command(argv, script, resume=False)
    # The generation that the file named holds; --resume takes the checkpoint, as new or one newer.
    return "generation %d is saved in %s; continue with: %s" % (
        (mpi_launch.generations_in_mean_file(paths["current"]) or saved) - 1, paths["current"],
        mpi_launch.continue_command(argv, script))


def run_rank(argv):
    mpi_launch.keep_freed_memory()
    MPI = mpi_launch.start_mpi()
    comm = MPI.COMM_WORLD
    channel = mpi_protocol.Channel(comm)
    try:
        hosts = mpi_launch.print_ranks_per_host(comm)  # every rank takes part; the master prints the line
        if channel.rank != mpi_protocol.MASTER_RANK:
            return run_worker(channel)
        try:
            settings = parse_settings(argv)
            # The lock first: between it and the end of this process no other run touches these files.
            game = check_settings(settings, run_lock=take_run_lock(settings))
        except SystemExit as exit_request:  # argparse already printed why (or --help)
            stop_workers(channel, "usage error")
            return int(exit_request.code or 0)
        except UsageError as error:
            print("error: %s" % cli.shortened(str(error)), file=sys.stderr, flush=True)
            stop_workers(channel, "usage error")
            return 2
        if channel.size < 2:
            print("error: training needs at least 2 MPI ranks (a master and a worker): use -np 2 or more",
                  file=sys.stderr, flush=True)
            return 2
        return run_master(channel, settings, game, settings_given(argv), hosts)
    except BaseException as error:
        # An uncaught exception on one rank would leave the others waiting forever: end the job.
        if channel.rank != mpi_protocol.MASTER_RANK:
            report_failure(channel, error)
        elif isinstance(error, RunEndingError):
            print("error: %s" % cli.shortened(str(error)), file=sys.stderr)
        else:
            print("error: rank %d of %d crashed:" % (channel.rank, channel.size), file=sys.stderr)
            traceback.print_exc(file=sys.stderr)
        sys.stderr.flush()
        channel.abort(1)
        return 1


def stop_workers(channel, reason, grace_s=STOP_GRACE_S):
    """Tell every worker to stop and wait until each has: a rank that exits early makes mpiexec kill the rest.

    A worker sees the Stop between two steps of its episode (STOP_LOOK_S); one whose env is stuck inside a step
    for `grace_s` ends the job (WorkersBusyError), since all that matters is already saved.
    """
    worker_ranks = set(range(1, channel.size))
    channel.send_to_each(mpi_protocol.Stop(reason), sorted(worker_ranks))
    deadline = time.monotonic() + grace_s

    def check_deadline():
        if time.monotonic() > deadline:
            raise WorkersBusyError(
                "rank%s %s still in an episode %.0f s after being told to stop; ending the job"
                % ("s" if len(worker_ranks) > 1 else "", ", ".join(map(str, sorted(worker_ranks))), grace_s))

    while worker_ranks:
        rank, message = mpi_protocol.wait_for(channel.poll, check_deadline)
        if isinstance(message, mpi_protocol.Failure):
            raise worker_failed(message)
        if isinstance(message, mpi_protocol.Stop):  # results still in flight are dropped
            worker_ranks.discard(rank)
    channel.flush()


def report_failure(channel, error):
    """On a worker: tell the master why this rank cannot go on, and let it end the job.

    The master ends it once the generation it may be saving is on disk, the traceback on its stdout and the one
    line on stderr; if it has not within FAILURE_GRACE_S (it is gone, or stuck), this rank ends it, saying both.
    """
    if isinstance(error, RolloutError):
        text = str(error)
    else:
        text = "rank %d of %d crashed: %s: %s" % (channel.rank, channel.size, type(error).__name__, error)
    details = traceback.format_exc()
    channel.send(mpi_protocol.Failure(text, details), mpi_protocol.MASTER_RANK)
    time.sleep(FAILURE_GRACE_S)
    print("%serror: %s" % (details, text), file=sys.stderr, flush=True)  # no master to show the traceback: here
    channel.abort(1)


if __name__ == "__main__":
    import train  # run as the module `train`, so the classes in MPI messages have one name in every process

    sys.exit(train.main())
