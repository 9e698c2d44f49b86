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

import argparse
import dataclasses
import json
import math
import os
import sys

import numpy as np

import cli
from run_files import SUFFIXES

HISTORY_COLUMNS = ("generation", "elapsed_s", "fitness_mean", "fitness_min", "fitness_max", "sigma")
# Longest first, so "X.best.json" is not taken for run "X.best" with suffix ".json".
RUN_FILE_SUFFIXES = sorted(SUFFIXES.values(), key=len, reverse=True)
HISTORY_SUFFIX = SUFFIXES["history"]
EVALUATIONS_SUFFIX = SUFFIXES["evaluations"]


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
        return float(self.history["elapsed_s"][-1])


def newest_run(log_dir: str) -> str:
    """Prefix path of the run in `log_dir` whose history was written last."""
    if not os.path.isdir(log_dir):
        raise RunError("no log directory %s: train first (python train.py GAME) or name a run" % log_dir)
    histories = [os.path.join(log_dir, name) for name in os.listdir(log_dir)
                 if name.endswith(HISTORY_SUFFIX) and not name.startswith(".tmp-")]
    if not histories:
        raise RunError("no runs in %s (no *%s file): train first or name another directory"
                       % (log_dir, HISTORY_SUFFIX))
    newest = max(histories, key=lambda path: (os.path.getmtime(path), path))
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
        if os.path.isfile(candidate + HISTORY_SUFFIX):
            return candidate
        suffix = next((suffix for suffix in RUN_FILE_SUFFIXES if candidate.endswith(suffix)), None)
        if suffix and os.path.isfile(candidate):
            prefix = candidate[: -len(suffix)]
            if os.path.isfile(prefix + HISTORY_SUFFIX):
                return prefix
            raise RunError("%s is not a run file: no %s beside it" % (candidate, prefix + HISTORY_SUFFIX))
    if os.path.isfile(target):
        raise RunError("%s is not a run file: name a run (log/GAME.OPTIMIZER.EPISODES.POP), one of its "
                       "files (RUN%s) or a log directory" % (target, ", RUN".join(SUFFIXES.values())))
    if any(target.endswith(suffix) for suffix in RUN_FILE_SUFFIXES):
        raise RunError("no run file %s" % target)
    raise RunError("no run %s: there is no %s" % (target, " nor ".join(candidate + HISTORY_SUFFIX
                                                                      for candidate in candidates)))


def _read_table(path: str) -> tuple[dict, dict[str, np.ndarray]]:
    """The `meta` block and the columns of a hist/log JSON file."""
    try:
        with open(path, encoding="utf-8") as stream:
            document = json.load(stream)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise RunError("cannot read %s (%s)" % (path, error)) from None
    if not (isinstance(document, dict) and isinstance(document.get("columns"), list)
            and isinstance(document.get("rows"), list)):
        raise RunError("%s is not a run file: it has no 'columns' and 'rows'" % path)
    columns = document["columns"]
    if any(not isinstance(row, list) or len(row) != len(columns) for row in document["rows"]):
        raise RunError("%s is not a run file: a row does not match its %d columns" % (path, len(columns)))
    try:
        values = np.array([[math.nan if value is None else value for value in row] for row in document["rows"]],
                          dtype=float).reshape(len(document["rows"]), len(columns))
    except (TypeError, ValueError):
        raise RunError("%s is not a run file: a row holds a value that is not a number" % path) from None
    return document.get("meta") or {}, {column: values[:, index] for index, column in enumerate(columns)}


def load_run(prefix: str) -> Run:
    """Read the run whose files start with `prefix` (as find_run returns it)."""
    meta, history = _read_table(prefix + HISTORY_SUFFIX)
    missing = [column for column in HISTORY_COLUMNS if column not in history]
    if missing:
        raise RunError("%s is not a run history: it has no column %s" % (prefix + HISTORY_SUFFIX, ", ".join(missing)))
    if len(history["generation"]) == 0:
        raise RunError("run %s has no completed generation yet" % prefix)
    if os.path.isfile(prefix + EVALUATIONS_SUFFIX):
        _, evaluations = _read_table(prefix + EVALUATIONS_SUFFIX)
    else:  # the history repeats each evaluation's score, without its spread
        evaluated = np.isfinite(history.get("eval_score", np.full(len(history["generation"]), math.nan)))
        evaluations = {column: history[column][evaluated]
                       for column in ("generation", "elapsed_s", "eval_score") if column in history}
    if "eval_score" not in evaluations:
        evaluations = {"generation": np.zeros(0), "elapsed_s": np.zeros(0), "eval_score": np.zeros(0)}
    return Run(meta.get("run") or os.path.basename(prefix), prefix, meta, history, evaluations)


def _finite_or_none(values: np.ndarray):
    finite = values[np.isfinite(values)]
    return finite if len(finite) else None


def summary(run: Run) -> dict:
    """The run's headline figures: generations, wall time, final and best evaluation."""
    settings = run.meta.get("settings", {})
    scores = run.evaluations["eval_score"]
    finite_scores = _finite_or_none(scores)
    best_index = int(np.nanargmax(scores)) if finite_scores is not None else None
    return {
        "run": run.name,
        "env_id": run.meta.get("game", {}).get("env_id"),
        "optimizer": settings.get("optimizer"),
        "population": (settings["num_worker"] * settings["num_worker_trial"]
                       if "num_worker" in settings and "num_worker_trial" in settings else None),
        "param_count": run.meta.get("param_count"),
        "generations": run.generations,
        "train_steps": int(run.history["train_steps_total"][-1]) if "train_steps_total" in run.history else None,
        "wall_time_min": run.wall_time_s / 60.0,
        "final_fitness_mean": float(run.history["fitness_mean"][-1]),
        "best_fitness_max": float(np.nanmax(run.history["fitness_max"])),
        "evaluations": len(scores),
        "final_eval_score": float(finite_scores[-1]) if finite_scores is not None else None,
        "best_eval_score": float(scores[best_index]) if best_index is not None else None,
        "best_eval_generation": int(run.evaluations["generation"][best_index]) if best_index is not None else None,
        "final_sigma": float(run.history["sigma"][-1]),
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
        details.append("best evaluation %.2f (generation %d)" % (figures["best_eval_score"],
                                                                 figures["best_eval_generation"]))
    return "%s: training progress\n%s" % (run.name, ", ".join(str(item) for item in details if item))


def _duration(seconds: float) -> str:
    if seconds < 120:
        return "%.1f s" % seconds
    if seconds < 2 * 3600:
        return "%.1f min" % (seconds / 60)
    return "%.1f h" % (seconds / 3600)


def save_figure(figure, path: str, dpi: int = 100) -> None:
    """Write `figure` to `path`; the format follows the extension (png, pdf, svg, ...)."""
    extension = os.path.splitext(path)[1].lstrip(".").lower()
    supported = figure.canvas.get_supported_filetypes()
    if extension not in supported:
        raise RunError("cannot write %s: use one of the extensions %s" % (path, ", ".join(sorted(supported))))
    try:
        figure.savefig(path, dpi=dpi)
    except OSError as error:
        raise RunError("cannot write %s (%s)" % (path, error.strerror or error)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = cli.OneLineErrorParser(prog="plot_progress.py", description="Plot a training run's progress (fitness, evaluations, sigma, "
                                                 "speed) from its files in log/.")
    parser.add_argument("run", nargs="?", default=None,
                        help="a run (log/GAME.OPTIMIZER.EPISODES.POP), any of its files, or a log directory "
                             "(its newest run); default: the newest run in --log_dir")
    parser.add_argument("-o", "--output", default=None,
                        help="image to write (png, pdf, svg); default: RUN.progress.png in the current directory")
    parser.add_argument("--log_dir", default="log", help="where to look for runs (default: log)")
    parser.add_argument("--dpi", type=int, default=100, help="resolution of raster images (default: 100)")
    return parser


def main(argv=None) -> int:
    arguments = build_parser().parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")  # the command line writes files; it needs no display
    try:
        run = load_run(find_run(arguments.run, arguments.log_dir))
        output = arguments.output or run.name + ".progress.png"
        save_figure(plot_run(run), output, arguments.dpi)
    except RunError as error:
        print("error: %s" % error, file=sys.stderr)
        return 2
    print(format_summary(summary(run)))
    print("wrote %s" % output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
