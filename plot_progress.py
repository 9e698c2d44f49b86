"""Plot a training run's progress from its files in log/ (log/README.md describes them).

    python plot_progress.py                                   # newest run in ./log -> RUN.progress.png
    python plot_progress.py log/bullet_racecar.cma.1.32 -o progress.png
    python plot_progress.py log/bullet_racecar.cma.1.32.hist.json
    python plot_progress.py some/log_dir                       # its newest run

One 2x2 figure: fitness (best, mean, worst of the population, and the evaluations of the
mean) against generation and against wall-clock time, sigma, and environment steps per second.
plot_training_progress.ipynb draws the same figure with these functions.
"""

from __future__ import annotations

import cli

if __name__ == "__main__":  # a stop signal during the imports below: one line, no traceback
    cli.stop_quietly_while_starting()

import argparse
import dataclasses
import errno
import math
import numbers
import os
import sys
import warnings

import numpy as np

import run_files
from run_files import SUFFIXES

HISTORY_COLUMNS = ("generation", "elapsed_s", "fitness_mean", "fitness_min", "fitness_max", "sigma")
EVALUATION_COLUMNS = ("generation", "elapsed_s", "eval_score")
DPI_RANGE = (10, 1000)
# Beyond this an axis's span (max - min) overflows in matplotlib; no real run's figures come near it.
MAX_PLOTTED_MAGNITUDE = 1e300
# Longest first, so "X.best.json" is not taken for run "X.best" with suffix ".json".
RUN_FILE_SUFFIXES = sorted(SUFFIXES.values(), key=len, reverse=True)
HISTORY_SUFFIX = SUFFIXES["history"]
EVALUATIONS_SUFFIX = SUFFIXES["evaluations"]
JOURNAL_SUFFIX = SUFFIXES["journal"]
JOURNAL_ADVICE = "remove it, or put back the journal train.py wrote, to plot the run"


class RunError(Exception):
    """The user named no usable run; the message says what is wrong."""


@dataclasses.dataclass
class Run:
    """A run's history and evaluations as float arrays by column (null -> nan)."""

    name: str
    prefix: str  # path without suffix, e.g. log/bullet_racecar.cma.1.32
    meta: dict
    history: dict[str, np.ndarray]
    evaluations: dict[str, np.ndarray]

    @property
    def generations(self) -> int:
        return len(self.history["generation"])

    @property
    def wall_time_s(self) -> float:
        """Seconds from the run's start to its last generation (0 if no row says)."""
        finite = self.history["elapsed_s"][np.isfinite(self.history["elapsed_s"])]
        return float(finite[-1]) if len(finite) else 0.0


def newest_run(log_dir: str) -> str:
    """Prefix path of the run in `log_dir` whose history was written last."""
    if not os.path.isdir(log_dir):
        raise RunError("no log directory %s: train first (python train.py GAME) or name a run" % cli.shown(log_dir))
    try:
        names = os.listdir(log_dir)
    except OSError as error:
        raise RunError("cannot list %s (%s): name a run or another directory"
                       % (cli.shown(log_dir), error.strerror)) from None
    histories = {}
    for name in names:
        if name.endswith(HISTORY_SUFFIX) and not name.startswith(run_files.TEMPORARY_PREFIX):
            path = os.path.join(log_dir, name)
            try:
                histories[path] = os.stat(path).st_mtime
            except OSError:  # a dangling link, or removed since the listing
                continue
    if not histories:
        raise RunError("no runs in %s (no *%s file): train first or name another directory"
                       % (cli.shown(log_dir), HISTORY_SUFFIX))
    newest = max(histories, key=lambda path: (histories[path], path))
    return newest[: -len(HISTORY_SUFFIX)]


def find_run(target: str | None = None, log_dir: str = "log") -> str:
    """Prefix path of a run named by `target`.

    `target` is None (the newest run in `log_dir`), a directory (its newest run), a run prefix
    (log/bullet_racecar.cma.1.32), any of the run's files, or a run name inside `log_dir`.
    """
    if target is None:
        return newest_run(log_dir)
    target = os.fspath(target)
    if os.path.isdir(target):
        return newest_run(target)
    candidates = [target]
    if not os.path.dirname(target):
        candidates.append(os.path.join(log_dir, target))
    for candidate in candidates:
        # lexists, not isfile: a history that is a FIFO or a device is refused by load_run, in one line
        if os.path.lexists(candidate + HISTORY_SUFFIX):
            return candidate
        suffix = next((suffix for suffix in RUN_FILE_SUFFIXES if candidate.endswith(suffix)), None)
        if suffix and os.path.lexists(candidate):
            prefix = candidate[: -len(suffix)]
            if os.path.lexists(prefix + HISTORY_SUFFIX):
                return prefix
            raise RunError("%s is not a run file: no %s beside it" % (cli.shown(candidate),
                                                                       cli.shown(prefix + HISTORY_SUFFIX)))
    if os.path.isfile(target):
        raise RunError("%s is not a run file: name a run (log/GAME.OPTIMIZER.EPISODES.POP), one of its "
                       "files (RUN%s) or a log directory" % (cli.shown(target), ", RUN".join(SUFFIXES.values())))
    if any(target.endswith(suffix) for suffix in RUN_FILE_SUFFIXES):
        raise RunError("no run file %s" % cli.shown(target))
    raise RunError("no run %s: there is no %s" % (cli.shown(target), " nor ".join(
        cli.shown(candidate + HISTORY_SUFFIX) for candidate in candidates)))


def _read_table(path: str, what: str = "a run's .hist.json or .log.json file") -> tuple[dict, dict[str, np.ndarray]]:
    """The `meta` block ({} unless it is an object) and the columns of a hist/log JSON file, as float arrays.

    null, non-finite and unplottable (beyond +-MAX_PLOTTED_MAGNITUDE) values are nan; true/false are 1/0.
    RunError, in one line, for anything that is not such a table.
    """
    try:
        document = cli.read_json_file(path, what)
    except cli.InputFileError as error:
        raise RunError(str(error)) from None
    shown = cli.shown(path)
    if not (isinstance(document, dict) and isinstance(document.get("columns"), list)
            and isinstance(document.get("rows"), list)):
        raise RunError("%s is not a run file: it has no 'columns' and 'rows' lists; give the path of %s"
                       % (shown, what))
    columns, rows = document["columns"], document["rows"]
    if not all(isinstance(column, str) for column in columns) or len(set(columns)) != len(columns):
        raise RunError("%s is not a run file: its columns are not distinct names; give the path of %s" % (shown, what))
    meta = document.get("meta")
    return meta if isinstance(meta, dict) else {}, _as_columns(path, "give the path of " + what, columns, rows)


def _as_columns(path: str, advice: str, columns: list, rows: list) -> dict[str, np.ndarray]:
    """The table of `rows` (lists, one value per column) as float arrays by column, as _read_table says;
    a RunError ending in `advice` for a row that is not one."""
    shown = cli.shown(path)
    for number, row in enumerate(rows):
        if not isinstance(row, list) or len(row) != len(columns):
            raise RunError("%s is not a run file: row %d does not match its %d columns; %s"
                           % (shown, number, len(columns), advice))
        if not all(value is None or isinstance(value, numbers.Real) for value in row):  # true/false: 1/0
            raise RunError("%s is not a run file: row %d holds a value that is not a number; %s"
                           % (shown, number, advice))
    try:
        values = np.array([[math.nan if value is None else float(value) for value in row] for row in rows],
                          dtype=float).reshape(len(rows), len(columns))
    except OverflowError:
        raise RunError("%s is not a run file: a row holds an integer too large for a float; %s"
                       % (shown, advice)) from None
    values[~(np.abs(values) <= MAX_PLOTTED_MAGNITUDE)] = math.nan  # NaN too: the comparison is False
    return {column: values[:, index] for index, column in enumerate(columns)}


def _journal_rows(path: str) -> dict[str, list[dict]] | None:
    """{"generation": [...], "evaluation": [...]}: the named rows of a run's journal (NAME.rows.jsonl), None if
    it has none; RunError in one line for one that is not a regular file of sane size."""
    if not os.path.lexists(path):  # not isfile: a FIFO or device there is refused, not skipped
        return None
    try:
        return run_files.read_journal(path, JOURNAL_ADVICE)
    except cli.InputFileError as error:
        raise RunError(str(error)) from None


def _journal_table(path: str, rows: list[dict], columns) -> dict[str, np.ndarray]:
    """The journal's named `rows` as _read_table's columns, `columns` of them."""
    columns = list(columns)
    return _as_columns(path, JOURNAL_ADVICE, columns, [[row.get(column) for column in columns] for row in rows])


def _require_columns(path: str, table: dict, required, what: str) -> None:
    missing = [column for column in required if column not in table]
    if missing:
        raise RunError("%s is not %s: it has no column %s" % (cli.shown(path), what, ", ".join(missing)))


def _run_name(meta: dict, prefix: str) -> str:
    """The run's name: its meta's "run" if that is a plain file name, else the files' name."""
    name = meta.get("run")
    if isinstance(name, str) and name and name.isprintable() and os.path.basename(name) == name \
            and name not in (".", ".."):
        return name
    return os.path.basename(prefix)


def load_run(prefix: str) -> Run:
    """Read the run whose files start with `prefix` (as find_run returns it)."""
    history_path = prefix + HISTORY_SUFFIX
    meta, history = _read_table(history_path, "a run's .hist.json file")
    _require_columns(history_path, history, HISTORY_COLUMNS, "a run history")
    journal_path = prefix + JOURNAL_SUFFIX
    journal = _journal_rows(journal_path) or {"generation": [], "evaluation": []}
    # The tables are rewritten at most once a second during a run, so after a kill they can lag the journal,
    # which has every row on disk.
    if len(journal["generation"]) > len(history["generation"]):
        history = _journal_table(journal_path, journal["generation"], history)
    if len(history["generation"]) == 0:
        raise RunError("run %s has no completed generation yet" % cli.shown(prefix))
    evaluations_path = prefix + EVALUATIONS_SUFFIX
    if os.path.lexists(evaluations_path):  # not isfile: a FIFO or device there is refused, not skipped
        _, evaluations = _read_table(evaluations_path, "a run's .log.json file")
        _require_columns(evaluations_path, evaluations, EVALUATION_COLUMNS, "a run's evaluations")
        columns = list(evaluations)
    else:  # the history repeats each evaluation's score, without its spread
        evaluated = np.isfinite(history.get("eval_score", np.full(len(history["generation"]), math.nan)))
        evaluations = {column: history[column][evaluated] for column in EVALUATION_COLUMNS if column in history}
        columns = list(journal["evaluation"][0]) if journal["evaluation"] else []
    if len(journal["evaluation"]) > len(evaluations.get("generation", ())):
        evaluations = _journal_table(journal_path, journal["evaluation"], columns)
        _require_columns(journal_path, evaluations, EVALUATION_COLUMNS, "a run's journal")
    if "eval_score" not in evaluations:
        evaluations = {"generation": np.zeros(0), "elapsed_s": np.zeros(0), "eval_score": np.zeros(0)}
    return Run(_run_name(meta, prefix), prefix, meta, history, evaluations)


def _finite_or_none(values: np.ndarray):
    finite = values[np.isfinite(values)]
    return finite if len(finite) else None


def _dict_in(mapping: dict, key: str) -> dict:
    value = mapping.get(key)
    return value if isinstance(value, dict) else {}


def _plain(value, kind):
    """`value` if it is of `kind` (a str, or a number that is not a bool), else None: a hand-edited meta block
    shows as '-' rather than failing."""
    if kind is str:
        return value if isinstance(value, str) and value.isprintable() else None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return value if isinstance(value, int) or math.isfinite(value) else None


def _last_finite(values: np.ndarray):
    finite = _finite_or_none(values)
    return float(finite[-1]) if finite is not None else None


def _whole(value):
    return int(value) if value is not None and math.isfinite(value) else None


def summary(run: Run) -> dict:
    """The run's headline figures: generations, wall time, final and best evaluation (None where unknown)."""
    settings = _dict_in(run.meta, "settings")
    scores = run.evaluations["eval_score"]
    finite_scores = _finite_or_none(scores)
    best_index = int(np.nanargmax(scores)) if finite_scores is not None else None
    workers, trials = _plain(settings.get("num_worker"), int), _plain(settings.get("num_worker_trial"), int)
    fitness_max = _finite_or_none(run.history["fitness_max"])
    wall_time_s = _last_finite(run.history["elapsed_s"])
    return {
        "run": run.name,
        "env_id": _plain(_dict_in(run.meta, "game").get("env_id"), str),
        "optimizer": _plain(settings.get("optimizer"), str),
        "population": workers * trials if workers is not None and trials is not None else None,
        "param_count": _plain(run.meta.get("param_count"), int),
        "generations": run.generations,
        "train_steps": _whole(_last_finite(run.history["train_steps_total"])) if "train_steps_total" in run.history
        else None,
        "wall_time_min": wall_time_s / 60.0 if wall_time_s is not None else None,
        "final_fitness_mean": _last_finite(run.history["fitness_mean"]),
        "best_fitness_max": float(fitness_max.max()) if fitness_max is not None else None,
        "evaluations": len(scores),
        "final_eval_score": float(finite_scores[-1]) if finite_scores is not None else None,
        "best_eval_score": float(scores[best_index]) if best_index is not None else None,
        "best_eval_generation": _whole(run.evaluations["generation"][best_index]) if best_index is not None else None,
        "final_sigma": _last_finite(run.history["sigma"]),
    }


def format_summary(figures: dict) -> str:
    """summary() as an aligned two-column table."""
    lines = []
    for key, value in figures.items():
        if value is None:
            text = "-"
        elif isinstance(value, float):
            text = "%.4g" % value if key == "final_sigma" else "%.2f" % value
        else:
            text = str(value)
        lines.append("%-22s %s" % (key, text))
    return "\n".join(lines)


def _time_scale(seconds: float) -> tuple[float, str]:
    """Divisor and unit for a wall-clock axis: minutes unless the run is very short or very long."""
    if seconds < 120:
        return 1.0, "s"
    if seconds > 10 * 3600:
        return 3600.0, "h"
    return 60.0, "min"


def _plot_fitness(axes, x, run: Run, x_evaluations, x_label: str) -> None:
    history, evaluations = run.history, run.evaluations
    axes.fill_between(x, history["fitness_min"], history["fitness_max"], color="tab:blue", alpha=0.12,
                      linewidth=0, label="population range")
    axes.plot(x, history["fitness_max"], color="tab:green", linewidth=1.2, label="best in population")
    axes.plot(x, history["fitness_mean"], color="tab:blue", linewidth=1.8, label="population mean")
    axes.plot(x, history["fitness_min"], color="tab:red", linewidth=1.0, alpha=0.8, label="worst in population")
    if len(evaluations["eval_score"]):
        spread = evaluations.get("eval_std")
        axes.errorbar(x_evaluations, evaluations["eval_score"], yerr=spread, fmt="o", color="black",
                      markersize=4, capsize=2, elinewidth=0.8, zorder=3,
                      label="evaluation of the mean" + (" (± std)" if spread is not None else ""))
        best_so_far = np.fmax.accumulate(evaluations["eval_score"])
        axes.step(np.append(x_evaluations, x[-1]), np.append(best_so_far, best_so_far[-1]), where="post",
                  color="darkorange", linewidth=1.6, label="best evaluation so far")
    axes.set_xlabel(x_label)
    axes.set_ylabel("fitness (episode reward)")
    axes.grid(True, alpha=0.3)


def plot_run(run: Run, figure=None):
    """Draw the 2x2 progress figure of `run` on `figure` (a new matplotlib Figure when None)."""
    from matplotlib.figure import Figure  # no pyplot: no global figure registry, any backend
    from matplotlib.ticker import EngFormatter, MaxNLocator

    if figure is None:
        figure = Figure(figsize=(12, 8), layout="constrained")
    history, evaluations = run.history, run.evaluations
    generation = history["generation"]
    scale_s, unit = _time_scale(run.wall_time_s)
    fitness_row, detail_row = figure.subfigures(2, 1, height_ratios=(1.1, 1))
    by_generation, by_time = fitness_row.subplots(1, 2)
    sigma_axes, speed_axes = detail_row.subplots(1, 2)

    _plot_fitness(by_generation, generation, run, evaluations["generation"], "generation")
    by_generation.set_title("fitness per generation")
    _plot_fitness(by_time, history["elapsed_s"] / scale_s, run, evaluations["elapsed_s"] / scale_s,
                  "wall-clock time (%s)" % unit)
    by_time.set_title("fitness against wall-clock time")
    by_time.set_xlim(left=0)
    # One legend for both fitness panels, below them: inside it would hide the curves.
    fitness_row.legend(*by_generation.get_legend_handles_labels(), loc="outside lower center", ncols=6,
                       fontsize="small", frameon=False)

    sigma_axes.plot(generation, history["sigma"], color="tab:purple", linewidth=1.6)
    sigma = _finite_or_none(history["sigma"])
    if sigma is not None and sigma.min() > 0 and sigma.max() / sigma.min() > 20:
        sigma_axes.set_yscale("log")  # a decaying sigma spans decades
    sigma_axes.set_title("step size sigma (root mean square)")
    sigma_axes.set_xlabel("generation")
    sigma_axes.set_ylabel("sigma (parameter units)")
    sigma_axes.grid(True, alpha=0.3)

    if "steps_per_s" in history:
        speed_axes.plot(generation, history["steps_per_s"], color="tab:brown", linewidth=1.4,
                        label="steps per second")
        speed_axes.set_ylim(bottom=0)
        speed_axes.yaxis.set_major_formatter(EngFormatter())  # 120 k, not 120000
        speed_axes.set_ylabel("environment steps per second")
    cap = history.get("episode_cap")
    if cap is not None and np.nanmax(cap) >= 0:  # --cap_time: show the training episodes' step cap
        cap_axes = speed_axes.twinx()
        cap_axes.plot(generation, np.where(cap >= 0, cap, np.nan), color="tab:gray", linestyle="--",
                      label="training episode step cap")
        cap_axes.set_ylabel("step cap (steps)")
        lines = speed_axes.get_lines() + cap_axes.get_lines()
        speed_axes.legend(lines, [line.get_label() for line in lines], fontsize="small", loc="best")
    speed_axes.set_title("throughput (training and evaluation episodes)")
    speed_axes.set_xlabel("generation")
    speed_axes.grid(True, alpha=0.3)
    for axes in (by_generation, sigma_axes, speed_axes):
        axes.xaxis.set_major_locator(MaxNLocator(integer=True))

    figure.suptitle(_title(run), fontsize="large")
    return figure


def _title(run: Run) -> str:
    figures = summary(run)
    details = [figures["env_id"], figures["optimizer"],
               "population %s" % figures["population"] if figures["population"] else None,
               "%s parameters" % figures["param_count"] if figures["param_count"] else None,
               "%d generations in %s" % (figures["generations"], _duration(run.wall_time_s))]
    if figures["best_eval_score"] is not None:
        generation = figures["best_eval_generation"]
        details.append("best evaluation %.2f%s" % (figures["best_eval_score"],
                                                   " (generation %d)" % generation if generation is not None else ""))
    return "%s: training progress\n%s" % (run.name, ", ".join(str(item) for item in details if item))


def _duration(seconds: float) -> str:
    if seconds < 120:
        return "%.1f s" % seconds
    if seconds < 2 * 3600:
        return "%.1f min" % (seconds / 60)
    return "%.1f h" % (seconds / 3600)


def save_figure(figure, path: str, dpi: int = 100) -> None:
    """Write `figure` to `path`; the format follows the extension (png, pdf, svg, ...).

    The image goes to a temporary file beside `path`, renamed onto it once complete and synced: a
    failed write (a full disk) or an interruption leaves no file under that name, nor the temporary.
    """
    extension = os.path.splitext(path)[1].lstrip(".").lower()
    supported = figure.canvas.get_supported_filetypes()
    if extension not in supported:
        raise RunError("cannot write %s: use one of the extensions %s"
                       % (cli.shown(path), ", ".join(sorted(supported))))
    if os.path.isdir(path):
        raise RunError("cannot write %s: it is a directory; give the path of an image file" % cli.shown(path))
    temporary = None
    try:
        with cli.deferred_stop():  # the temporary is created and remembered as one step
            handle, temporary = run_files.temporary_beside(path)
        with open(handle, "wb") as stream:
            figure.savefig(stream, format=extension, dpi=dpi)
            stream.flush()
            os.fsync(stream.fileno())
        with cli.deferred_stop():
            os.replace(temporary, path)
            temporary = None
    except OSError as error:
        # makedirs says "File exists" when a part of the path is a file
        reason = "a part of the path is a file" if isinstance(error, FileExistsError) else error.strerror or error
        hint = "free some space or pick another path" if error.errno == errno.ENOSPC else "pick another path"
        raise RunError("cannot write %s (%s): %s" % (cli.shown(path), reason, hint)) from None
    finally:
        with cli.deferred_stop():
            if temporary is not None and os.path.lexists(temporary):
                os.unlink(temporary)


def dpi_value(text: str) -> int:
    """--dpi: a whole number in DPI_RANGE."""
    try:
        dpi = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError("give a whole number of dots per inch, not %s" % cli.quoted(text)) from None
    if not DPI_RANGE[0] <= dpi <= DPI_RANGE[1]:
        raise argparse.ArgumentTypeError("give %d to %d dots per inch, not %s" % (DPI_RANGE + (cli.quoted(dpi),)))
    return dpi


def build_parser() -> argparse.ArgumentParser:
    parser = cli.OneLineErrorParser(prog="plot_progress.py",
                                    description="Plot a training run's progress (fitness, evaluations, sigma, "
                                                "speed) from its files in log/.")
    parser.add_argument("run", nargs="?", default=None,
                        help="a run (log/GAME.OPTIMIZER.EPISODES.POP), any of its files, or a log directory "
                             "(its newest run); default: the newest run in --log_dir")
    parser.add_argument("-o", "--output", default=None,
                        help="image to write (png, pdf, svg); default: RUN.progress.png in the current directory")
    parser.add_argument("--log_dir", default="log", help="where to look for runs (default: log)")
    parser.add_argument("--dpi", type=dpi_value, default=100,
                        help="resolution of raster images, %d to %d (default: 100)" % DPI_RANGE)
    return parser


def main(argv=None) -> int:
    arguments = build_parser().parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")  # the command line writes files; it needs no display
    try:
        run = load_run(find_run(arguments.run, arguments.log_dir))
        output = arguments.output or run.name + ".progress.png"
        # A hand-made history's extreme values make numpy and matplotlib warn; the figure is drawn all the same.
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            save_figure(plot_run(run), output, arguments.dpi)
    except RunError as error:
        print("error: %s" % cli.shortened(str(error)), file=sys.stderr)  # bounded, whatever a message quoted
        return 2
    print(format_summary(summary(run)))
    print("wrote %s" % output)
    return 0


if __name__ == "__main__":
    sys.exit(cli.run_command(main))
