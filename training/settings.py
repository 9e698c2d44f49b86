"""argv -> Settings: every flag of train.py once, with its type, default and help (the README's table reads
them), and the game recipes that fill what the command line leaves out."""

import argparse
import dataclasses
import types
import typing
from typing import Optional

import cli
import config
import es
import run_files
import math

from training import sinks


# The settings that are optimizer options (es.OPTIMIZERS says which optimizer takes which), by the
# option's name in es.py; weight_decay and sigma_init every optimizer takes.
OPTIMIZER_OPTION_SETTINGS = {"sigma_decay": "sigma_decay", "antithetic": "antithetic", "cma_diagonal": "diagonal",
                             "update_rule": "update_rule", "learning_rate": "learning_rate",
                             "learning_rate_decay": "learning_rate_decay", "learning_rate_limit": "learning_rate_limit",
                             "top_directions": "top_directions", "sigma_alpha": "sigma_alpha",
                             "hidden_sigma": "sigma_scale", "momentum": "momentum", "max_speed": "max_speed",
                             "rank_fitness": "rank_fitness", "difference_ranks": "difference_ranks"}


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
        "help": "start a network with hidden layers as a random network: every layer's weights, the output "
                "layer's too, at N(0, GAIN^2 / its inputs), drawn from the run seed, the biases at 0; 0: every "
                "parameter at 0, as estool (a linear policy starts at 0 whatever the gain)"})
    readout_gain: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "the output layer's gain in --init_gain's random start; 0: the network starts acting nothing, as a "
                "linear policy does, on random hidden features; --init_gain's if unset"})
    hidden_sigma: float = dataclasses.field(default=1.0, metadata={
        "help": "the hidden layers' starting sigma as a share of --sigma_init (pepg, ses, snes; the output layer "
                "keeps --sigma_init): below 1 their part of each step shrinks, which is mostly noise while the "
                "output layer's carries the signal; 1: one sigma for all, as estool"})
    match_linear_step: bool = dataclasses.field(default=False, metadata={
        "help": "for a network started by --init_gain: multiply sigma and the learning rate (and their floors) by "
                "sqrt(observations) over the rms length of the start's last hidden features on unit-variance "
                "observations, so that a step of the output layer moves the actions as far as a linear policy's "
                "step does (estool's 75-15 hopper network reads features 5.24 times shorter); 0: as given"})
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
    progress_anneal_population: Optional[int] = dataclasses.field(default=None, metadata={
        "help": "the population whose generations --progress_anneal_start and --progress_anneal_end count: at "
                "population n x t they stretch by this over n x t, so the schedule spans the same number of "
                "candidates (about the same training steps) at every population; the run's own if unset"})
    update_rule: Optional[str] = dataclasses.field(default=None, metadata={
        "choices": tuple(es.UPDATE_RULES), "help": "how pepg and openes move the mean: adam (default), sgd, clipup"})
    learning_rate: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "step size of the mean for pepg and openes (clipup's max speed is twice it); optimizer default if unset"})
    learning_rate_decay: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "pepg and openes multiply the learning rate by this after each generation while it is above "
                "--learning_rate_limit; optimizer default (1: constant) if unset"})
    learning_rate_limit: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "the rate below which --learning_rate_decay stops (needed with it)"})
    rank_fitness: Optional[bool] = dataclasses.field(default=None, metadata={
        "kind": "switch", "help": "pepg and openes follow the centred ranks of the population's fitness (estool's "
                                  "way, on unless 0); 0: the fitness itself, so pepg's mean follows each mirrored "
                                  "pair's difference as it is (ARS's way)"})
    difference_ranks: bool = dataclasses.field(default=False, metadata={
        "help": "pepg's mean weighs each mirrored pair by the sign of its two sides' difference times the rank of "
                "its size among the pairs, not by their ranks in the population (with --paired_seeds the episodes' "
                "own spread then counts nowhere in the step)"})
    momentum: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "the momentum of --update_rule sgd and clipup (0.9 if unset): how much of the last velocity each "
                "step keeps"})
    max_speed: Optional[float] = dataclasses.field(default=None, metadata={
        "help": "clipup's cap on the length of a step (twice --learning_rate if unset); with a --learning_rate well "
                "under it, a larger --momentum averages more generations' gradients"})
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
    paired_seeds: bool = dataclasses.field(default=False, metadata={
        "help": "the two sides of each mirrored pair (mean + e, mean - e) play the same episode seeds, different "
                "pairs different ones (pepg, ses, openes, snes)"})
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
    unknown = [name for name in names if name not in sinks.LOGGERS]
    if unknown:
        raise argparse.ArgumentTypeError("unknown logger %s: choose from %s" % (cli.quoted(unknown[0]),
                                                                               ", ".join(sinks.LOGGERS)))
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
INVOCATION_SETTINGS = ("num_worker", "num_worker_trial", "generations", "steps", "target", "time_limit", "job_timeout",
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


def parse_command(argv):
    """(Settings, the names of the settings `argv` spells out), from one parse: the recipe fills the others."""
    not_given = object()  # not a string, so argparse leaves it as it is
    parser = build_parser()
    parser.set_defaults(**{field.name: not_given for field in dataclasses.fields(Settings)})
    parsed = vars(parser.parse_args(argv))
    names_given = frozenset(name for name, value in parsed.items() if value is not not_given)
    settings = Settings(**{name: value for name, value in parsed.items() if name in names_given})
    return with_recipe(settings, names_given), names_given


def parse_settings(argv):
    """The Settings of a command line (parse_command's, without the names)."""
    return parse_command(argv)[0]


# Settings of which a run takes one at most, each group with the line that refuses two (training/checks.py). A
# recipe's value for one of them yields to the command line's for another.
EXCLUSIVE_SETTINGS = types.MappingProxyType({
    ("resume", "fresh"): "--resume and --fresh contradict each other: pick one",
    ("common_seeds", "paired_seeds"): "--common_seeds gives every candidate the same episode seeds and --paired_seeds "
                                      "each mirrored pair its own: pick one",
})

# A recipe's setting that is the unit of others: it yields to the command line's value for any of them, so that
# generations given on the command line count the run's own population.
RECIPE_UNITS = types.MappingProxyType({"progress_anneal_population": ("progress_anneal_start", "progress_anneal_end")})

# The parts of a recipe that apply only to some runs: its optimizer's settings, and how that optimizer searches a
# policy with hidden layers (config.TRAINING_RECIPES).
RECIPE_PARTS = ("optimizer_settings", "network_settings")


def with_recipe(settings, names_given):
    """`settings` with the game's measured training recipe (config.TRAINING_RECIPES) wherever the
    command line gave no value; the recipe's optimizer settings only when its optimizer is the run's, and its
    network settings only then and for a policy with hidden layers."""
    recipe = config.TRAINING_RECIPES.get(settings.game) if settings.recipe else None
    if recipe is None:
        return settings
    chosen = {name: value for name, value in recipe.items() if name not in RECIPE_PARTS}
    optimizer = settings.optimizer if "optimizer" in names_given else chosen.get("optimizer", settings.optimizer)
    if optimizer == chosen.get("optimizer"):
        chosen.update(recipe.get("optimizer_settings", {}))
        if game_of(_given_first(settings, chosen, names_given)).hidden_sizes:
            chosen.update(recipe.get("network_settings", {}))
    return _given_first(settings, chosen, names_given)


def _given_first(settings, chosen, names_given):
    """`settings` with the `chosen` values of the settings the command line did not give, nor one that excludes a
    setting the command line turned on, nor the unit of a setting it gave."""
    excluded = {name for group in EXCLUSIVE_SETTINGS if any(getattr(settings, given) for given in
                                                            names_given.intersection(group)) for name in group}
    excluded.update(unit for unit, counted in RECIPE_UNITS.items() if names_given.intersection(counted))
    return dataclasses.replace(settings, **{name: value for name, value in chosen.items()
                                            if name not in names_given and name not in excluded})


def recipe_flags(game_name):
    """A game's recipe as the flags that spell it out, for the README's table: its settings and its optimizer's in
    one code span, then those a policy with hidden layers takes as well."""
    recipe = dict(config.TRAINING_RECIPES[game_name])
    network = recipe.pop("network_settings", {})
    recipe.update(recipe.pop("optimizer_settings", {}))
    cell = "`%s`" % _flags_of(recipe)
    return cell + ("; with hidden layers also `%s`" % _flags_of(network) if network else "")


def _flags_of(values):
    flags = {field.name: (dict(field.metadata).get("flags") or ("--" + field.name,))[-1]
             for field in dataclasses.fields(Settings)}
    return " ".join(flags[name] if value is True else "%s %s" % (flags[name], "0" if value is False else value)
                    for name, value in values.items())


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
