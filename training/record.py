"""The master's account of a run: its rows, handed to the sinks as they come, and the files in log/ with the
checkpoint that restores it (RunRecord)."""

import contextlib
import dataclasses
import importlib.metadata
import math
import os
import time

import numpy as np

import config
import run_files
from training import sinks
import platform

from training.dispatcher import RunEndingError
from training.evolution import model_module


SYNC_INTERVAL_S = 1.0  # how often the journal and checkpoint are synced to disk (a kill needs no sync; a power cut)
# .hist.json and .log.json, which the journal can always rebuild, are rewritten during a run at most this often
# (and whole at every stop): early in a run a rewrite would otherwise come every generation.
TABLE_REWRITE_INTERVAL_S = 1.0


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
    sinks (sinks.py) as it comes, and the files in log/ with the checkpoint that restores it."""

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
            run_files.legacy_checkpoint_path(self.settings.log_dir, self.settings.run_name)]}
        places.update(sinks.sink_paths(self.settings))
        return places

    def open_sinks(self, loggers):
        self.sinks = sinks.open_sinks(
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
