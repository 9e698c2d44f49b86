"""Refuse a bad command or checkpoint in one line before any rank starts: limits, the checks of every value
and of the run's files, the run's lock, and the resume point a checkpoint holds (checked once, handed on)."""

import argparse
import dataclasses
import math
import os
import typing
from typing import Optional

import cli
import config
import es
import run_files
from mpi import protocol
from training import sinks
from training.evolution import Evolution, StepScaleError, new_evolution
from training.settings import (EXCLUSIVE_SETTINGS, INVOCATION_SETTINGS, ignored_on_resume, OPTIMIZER_OPTION_SETTINGS,
                               SETTING_DEFAULTS, Settings, UsageError, file_name, game_of, settings_from_checkpoint,
                               value_type)


# Upper bounds on counts and sizes: far beyond any real run, low enough that nothing is built for minutes
# or runs out of memory before the check that would have refused it.
COUNT_LIMITS = {"num_worker": 100_000, "num_worker_trial": 100_000, "num_episode": 100_000, "eval_episodes": 100_000,
                "eval_steps": 10**9, "generations": 10**9, "steps": 10**15}

SIGMA_INIT_RANGE = (1e-8, 1e4)
INIT_GAIN_MAX = 100.0  # weights of 100 / sqrt(inputs) already saturate every tanh unit
HIDDEN_SIGMA_MIN = 1e-6  # of --sigma_init: the hidden layers then hardly move; far smaller underflows to a zero sigma
LEARNING_RATE_RANGE = (1e-9, 1e3)
MOMENTUM_MAX = 0.999  # a velocity that keeps more than this forgets too slowly to follow anything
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


@dataclasses.dataclass(frozen=True)
class StartPoint:
    """What a run starts from, built by the checks that passed it: the master takes it as it is."""
    settings: Settings  # a resume's are its checkpoint's, with the command's INVOCATION_SETTINGS
    game: config.Game
    evolution: Evolution
    saved: Optional[dict] = None  # a resume's checkpoint, its rows read from the journal
    notes: tuple = ()  # a resume's notes on settings its command line gave and its checkpoint overrides


def check_settings(settings, names_given=frozenset(), run_lock=None):
    """Catch nonsense before any rank starts, and return the StartPoint it checked. Raises UsageError.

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
        saved_settings, game, evolution, saved = load_resume_point(checkpoint, settings)
        return StartPoint(saved_settings, game, evolution, saved,
                          tuple(ignored_on_resume(settings, saved_settings, set(names_given))))
    if not settings.fresh:
        for held in (checkpoint, run_files.legacy_checkpoint_path(settings.log_dir, settings.run_name)):
            if os.path.lexists(held):
                raise UsageError("%s already holds this run: add --resume to continue it or --fresh to start over"
                                 % held)
    return StartPoint(settings, game, first_evolution(settings, game))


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
    suffixes = list(run_files.SUFFIXES.values()) + list(sinks.CSV_SUFFIXES.values()) + [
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


@dataclasses.dataclass(frozen=True)
class Allowed:
    """The values a number setting may take, and how a refusal says so (`--NAME must be PHRASE, got VALUE`).
    A bound of None is no bound; a setting left at None (not given) is not checked."""
    low: Optional[float]
    high: Optional[float]
    phrase: str
    low_open: bool = False  # the low bound itself is refused
    zero_too: bool = False  # 0 is allowed as well (it means "off")

    def admits(self, value):
        if self.zero_too and value == 0:
            return True
        above = self.low is None or (value > self.low if self.low_open else value >= self.low)
        return math.isfinite(value) and above and (self.high is None or value <= self.high)


ALLOWED = {
    "restarts": Allowed(0, 1000, "from 0 to 1000"),
    **{name: Allowed(1, None, "at least 1") for name in ("num_worker", "num_worker_trial", "num_episode",
                                                          "eval_episodes", "generations")},
    "eval_steps": Allowed(0, None, "0 (evaluate only at the stop) or more"),
    "steps": Allowed(1, None, "at least 1 environment step"),
    **{name: Allowed(*LEARNING_RATE_RANGE, "from %g to %g" % LEARNING_RATE_RANGE)
       for name in ("learning_rate", "learning_rate_limit")},
    "sigma_init": Allowed(*SIGMA_INIT_RANGE, "from %g to %g" % SIGMA_INIT_RANGE),
    **{name: Allowed(0, INIT_GAIN_MAX, "from 0 to %g" % INIT_GAIN_MAX) for name in ("init_gain", "readout_gain")},
    "hidden_sigma": Allowed(HIDDEN_SIGMA_MIN, 1, "from %g to 1" % HIDDEN_SIGMA_MIN),
    "top_directions": Allowed(0, 1, "a share in (0, 1]", low_open=True),
    "momentum": Allowed(0, MOMENTUM_MAX, "from 0 to %g" % MOMENTUM_MAX),
    "max_speed": Allowed(*LEARNING_RATE_RANGE, "from %g to %g" % LEARNING_RATE_RANGE),
    "sigma_alpha": Allowed(0, 1, "from 0 to 1"),
    **{name: Allowed(0, 1, "in (0, 1]", low_open=True) for name in ("sigma_decay", "learning_rate_decay")},
    "weight_decay": Allowed(0, WEIGHT_DECAY_MAX, "from 0 to %g" % WEIGHT_DECAY_MAX),
    "time_limit": Allowed(0.001, SECONDS_LIMIT, "from 0.001 to %d seconds" % SECONDS_LIMIT),
    "silence_timeout": Allowed(3 * protocol.HEARTBEAT_S, SECONDS_LIMIT, "0 (wait forever) or from %g to %d seconds" % (
        3 * protocol.HEARTBEAT_S, SECONDS_LIMIT), zero_too=True),
    "job_timeout": Allowed(JOB_TIMEOUT_MIN_S, SECONDS_LIMIT, "0 (no limit) or from %g to %d seconds" % (
        JOB_TIMEOUT_MIN_S, SECONDS_LIMIT), zero_too=True),
    "target": Allowed(None, None, "a finite score"),
    "seed_start": Allowed(0, 2**63 - 1, "from 0 to 2**63 - 1"),
    **{name: Allowed(1, COUNT_LIMITS["steps"], "at least 1 step") for name in ("train_max_steps", "train_max_steps_final")},
    "progress_anneal_population": Allowed(1, COUNT_LIMITS["num_worker"] * COUNT_LIMITS["num_worker_trial"],
                                          "a population of at least 1"),
    "fall_penalty": Allowed(-SHAPING_LIMIT, SHAPING_LIMIT, "a finite number from -%g to %g" % (SHAPING_LIMIT, SHAPING_LIMIT)),
    **{name: Allowed(0, PROGRESS_WEIGHT_MAX, "from 0 to %g" % PROGRESS_WEIGHT_MAX)
       for name in ("progress_weight", "progress_weight_final")},
}


def check_values(settings):
    """The checks of check_settings that need no file: every number in its range (ALLOWED, COUNT_LIMITS), the
    rules across settings, the game known; returns the game."""
    check_types(settings)
    check_run_name(settings)
    for name, limit in COUNT_LIMITS.items():
        value = getattr(settings, name)
        if value is not None and value > limit:
            raise UsageError("--%s %d is beyond any run this trains (at most %d)" % (name, value, limit))
    for name, allowed in ALLOWED.items():
        value = getattr(settings, name)
        if value is not None and not allowed.admits(value):
            raise UsageError("--%s must be %s, got %s" % (name, allowed.phrase, value))
    check_options_apply(settings)
    try:
        game = game_of(settings)
    except config.UnknownGameError as error:
        raise UsageError(str(error)) from None
    for refusal in setting_rule_refusals(settings, game):
        raise UsageError(refusal)
    return game


def check_options_apply(settings):
    """Refuse an optimizer's option given to another optimizer (es.OPTIMIZERS says which takes which)."""
    for name, option in OPTIMIZER_OPTION_SETTINGS.items():
        if getattr(settings, name) != SETTING_DEFAULTS[name] and option not in es.OPTIMIZERS[settings.optimizer].accepts:
            takers = [spec.name for spec in es.OPTIMIZERS.values() if option in spec.accepts]
            raise UsageError("--%s does not apply to -o %s; it applies to %s" % (
                name, settings.optimizer, ", ".join("-o " + taker for taker in takers)))


def setting_rule_refusals(settings, game):
    """What the rules across settings (and the game) refuse, each a one-line message."""
    walker = game.alive_bonus != 0  # pybullet's walkers: the only rewards with an alive bonus and a progress term
    # ask() builds the population (popsize x parameters doubles) a few times over: refuse what cannot fit.
    population_bytes = 4 * 8 * settings.popsize * game.param_count
    rules = (
        (settings.popsize < 2, "the population n x t must be at least 2: raise -n or -t"),
        (settings.learning_rate_decay not in (None, 1.0) and settings.learning_rate_limit is None,
         "--learning_rate_decay needs --learning_rate_limit, the rate where the decay stops (else it would stop at "
         "once, at the optimizer's preset or at --learning_rate)"),
        *((all(getattr(settings, name) for name in group), message) for group, message in EXCLUSIVE_SETTINGS.items()),
        *((getattr(settings, name) is not None and settings.update_rule not in rules,
           "--%s is an option of --update_rule %s, and this run's rule is %s: give --update_rule %s or drop --%s"
           % (name, " and ".join(rules), settings.update_rule or "the optimizer's adam", rules[-1], name))
          for name, rules in es.STEP_RULE_OPTIONS.items()),
        (settings.remove_alive_bonus > 0 and not walker,
         "%s pays no alive bonus (config.py knows one for pybullet's walkers only): drop --remove_alive_bonus"
         % settings.game),
        (settings.train_max_steps_final is not None and settings.train_max_steps is None,
         "--train_max_steps_final moves the cap of --train_max_steps: give --train_max_steps too"),
        (not 0 <= settings.progress_anneal_start <= settings.progress_anneal_end <= COUNT_LIMITS["generations"],
         "--progress_anneal_start and --progress_anneal_end must be generations with 0 <= start <= end, got %d and %d"
         % (settings.progress_anneal_start, settings.progress_anneal_end)),
        ((settings.progress_weight != 1.0 or settings.progress_weight_final not in (None, 1.0)) and not walker,
         "%s is not one of pybullet's walkers, whose reward has a progress term: drop --progress_weight"
         % settings.game),
        (population_bytes > machine_memory_bytes() // 2,
         "a population of %d candidates of %d parameters needs about %.1f GiB, more than half of this machine's "
         "%.1f GiB: lower -n or -t" % (settings.popsize, game.param_count, population_bytes / 2**30,
                                        machine_memory_bytes() / 2**30)),
    )
    return [message for refused, message in rules if refused]


def first_evolution(settings, game):
    """A new run's Evolution; UsageError for settings the optimizer itself refuses (no elite in a tiny population)
    and for --paired_seeds where it samples no mirrored pairs."""
    try:
        evolution = new_evolution(settings, game)
    except StepScaleError as error:
        raise UsageError(str(error)) from None
    except ValueError as error:
        raise UsageError("-o %s: %s: change -n, -t or the optimizer's settings" % (settings.optimizer, error)) from None
    optimizer = evolution.optimizer
    if settings.paired_seeds and all(optimizer.mirror_row(row) == row for row in range(optimizer.popsize)):
        sampler, remedy = (("-o %s with --antithetic 0" % settings.optimizer, "drop one of the two")
                           if settings.antithetic is False else
                           ("-o %s" % settings.optimizer, "drop the flag, or train with an optimizer that mirrors "
                                                           "its samples (pepg, ses, openes, snes)"))
        raise UsageError("--paired_seeds: %s samples no mirrored pairs: %s" % (sampler, remedy))
    return evolution


def journal_rows(checkpoint, journal, counts):
    """{"history_rows": [...], "evaluation_rows": [...]}: the first of the rows in `journal`, as many as `counts`
    says `checkpoint`'s run has; UsageError if the journal holds fewer."""
    if not (isinstance(counts, dict) and all(isinstance(counts.get(kind), int) for kind in ("history", "evaluations"))):
        raise UsageError("%s has no valid row counts: it is damaged or not ours; start over with --fresh" % checkpoint)
    try:
        rows = run_files.read_journal(journal, "it holds the run's rows: put back the journal train.py wrote, or "
                                               "start over with --fresh")
    except cli.InputFileError as error:
        raise UsageError(str(error)) from None
    history, evaluations = rows["generation"], rows["evaluation"]
    if len(history) < counts["history"] or len(evaluations) < counts["evaluations"]:
        raise UsageError("%s holds %d generation and %d evaluation rows but the checkpoint has %d and %d: it is "
                         "damaged; start over with --fresh" % (journal, len(history), len(evaluations),
                                                              counts["history"], counts["evaluations"]))
    return {"history_rows": history[:counts["history"]], "evaluation_rows": evaluations[:counts["evaluations"]]}


def load_resume_point(checkpoint, command_settings):
    """(settings, game, evolution, saved) of the checkpoint that `command_settings` resumes, every part checked
    first: a missing, damaged, foreign or inconsistent checkpoint is a one-line UsageError before any rank starts."""
    legacy = run_files.legacy_checkpoint_path(command_settings.log_dir, command_settings.run_name)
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
        # A run started with --fresh is resumed all the same: its checkpoint says fresh, the resume is not.
        settings = settings_from_checkpoint(saved["settings"], resume=True, fresh=False, **invocation)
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
