"""Where a generation's row goes as the run goes: the progress line, a CSV, TensorBoard (and, while an evaluation
of the mean runs, how far it is: EvaluationProgress).

The master builds one named row per generation (a dict keyed by RunRecord.HISTORY_COLUMNS, training/record.py)
and one per evaluation of the mean (EVALUATION_COLUMNS), and hands each to every sink here.
A sink is one class with `add_generation(row)`, `add_evaluation(row)` and `close()`; the files
in log/ (.hist.json and the others) are written from the same rows by RunRecord.save.

    python train.py cartpole_swingup --logger csv,tensorboard
    tensorboard --logdir log/tensorboard          # then open http://localhost:6006
    pandas.read_csv("log/cartpole_swingup.cma.1.32.hist.csv")
"""

import collections
import csv
import io
import math
import os
import time

import run_files

CSV_SUFFIXES = {"generation": ".hist.csv", "evaluation": ".log.csv"}
TENSORBOARD_DIRECTORY = "tensorboard"  # log/tensorboard/RUN, so `tensorboard --logdir log/tensorboard` shows every run


def format_duration(seconds):
    seconds = int(seconds)
    if seconds >= 3600:
        return "%dh%02dm" % (seconds // 3600, seconds % 3600 // 60)
    return "%dm%02ds" % (seconds // 60, seconds % 60) if seconds >= 60 else "%ds" % seconds


class ProgressLine:
    """One line on stdout per generation, with the time left when the run has a limit."""

    def __init__(self, settings):
        self.settings = settings
        self.started_at = time.monotonic()
        self.recent_durations_s = collections.deque(maxlen=10)
        self.best = "-"

    def add_evaluation(self, row):
        if row["best_eval_score"] is not None:
            self.best = "%.2f (gen %d)" % (row["best_eval_score"], row["best_eval_generation"])
        if row["at_stop"]:
            print("evaluated the mean once more at the stop: %.2f over %d episodes; best eval %s"
                  % (row["eval_score"], row["episodes"], self.best), flush=True)

    def add_generation(self, row):
        self.recent_durations_s.append(row["duration_s"])
        line = ("gen %4d  %8.1fs  mean %9.2f  min %9.2f  max %9.2f  std %8.2f  sigma %.4f  %7.0f steps/s  best eval %s"
                % (row["generation"], row["elapsed_s"], row["fitness_mean"], row["fitness_min"], row["fitness_max"],
                   row["fitness_std"], row["sigma"], row["steps_per_s"], self.best))
        if row["eval_score"] is not None:
            line += "  eval %.2f" % row["eval_score"]
        print(line + self._time_left(row["generation"] + 1), flush=True)

    def _time_left(self, generations_done):
        remaining = []
        per_generation_s = sum(self.recent_durations_s) / len(self.recent_durations_s)
        if self.settings.generations is not None:
            remaining.append((self.settings.generations - generations_done) * per_generation_s)
        if self.settings.time_limit is not None:
            remaining.append(self.settings.time_limit - (time.monotonic() - self.started_at))
        return "  eta %s" % format_duration(max(0.0, min(remaining))) if remaining else ""

    def close(self):
        pass


EVALUATION_PROGRESS_DELAY_S = 1.0  # on a terminal, an evaluation shorter than this shows no progress (most take less)
EVALUATION_PROGRESS_REDRAW_S = 0.25  # on a terminal, the progress line is redrawn at most this often
EVALUATION_PROGRESS_LINE_S = 5.0  # elsewhere (a log file), a progress line this often, the first after as long
REDRAW_LINE = "\x1b[1A\x1b[2K"  # cursor up a line, erase it: whole lines pass the launcher at once, a lone \r would wait


class EvaluationProgress:
    """`evaluating: 12/32 episodes, about 40s left` while an evaluation of the mean runs, as the master's gather
    (training/dispatcher.py's JobDispatcher) counts its episodes back: on a terminal one line redrawn in place, else a line every
    EVALUATION_PROGRESS_LINE_S. The time left counts down to when the episodes would all be back at the pace of
    those back so far."""

    def __init__(self, terminal):
        self.terminal = terminal
        self.total = self.done = 0
        self.started_at = self.shown_at = None  # when the first episode was given out; when a line was last shown
        self.done_at = None  # when the last episodes came back
        self.shown = None  # the line last shown

    def start(self, total):
        """A new gather, with `total` evaluation episodes among its jobs (0: none)."""
        self.end()
        self.total, self.done, self.started_at = total, 0, None

    def given(self):
        """An evaluation job was handed out: the evaluation's clock starts at the first."""
        if self.started_at is None:
            self.started_at = time.monotonic()

    def add(self, episodes):
        """`episodes` of the evaluation came back."""
        self.done += episodes
        self.done_at = time.monotonic()
        self.tick()

    def tick(self):
        """Show the progress if it is time to (the gather calls this between its looks, and on every result)."""
        if not self.total or self.started_at is None or self.done >= self.total:
            return
        now = time.monotonic()
        if self.terminal:
            due = now - self.started_at >= EVALUATION_PROGRESS_DELAY_S and (
                self.shown_at is None or now - self.shown_at >= EVALUATION_PROGRESS_REDRAW_S)
        else:
            due = now - (self.shown_at or self.started_at) >= EVALUATION_PROGRESS_LINE_S
        if due:
            self._show(now)

    def end(self):
        """The gather is over (done, interrupted or failed): a line redrawn on a terminal is left saying how far
        the evaluation got and in how long, not what was left."""
        if self.terminal and self.shown_at is not None:
            print("%sevaluated %d/%d episodes in %s" % (REDRAW_LINE, self.done, self.total, format_duration(
                time.monotonic() - self.started_at)), flush=True)
        self.total = 0
        self.shown_at = self.shown = None

    def _show(self, now):
        line = "evaluating: %d/%d episodes" % (self.done, self.total)
        if self.done:
            ends_at = self.started_at + (self.done_at - self.started_at) * self.total / self.done
            line += ", about %s left" % format_duration(max(0.0, ends_at - now))
        if line != self.shown:  # on a terminal the time left changes once a second: no redraw between
            print((REDRAW_LINE if self.terminal and self.shown_at is not None else "") + line, flush=True)
        self.shown_at, self.shown = now, line


class CsvSink:
    """NAME.hist.csv and NAME.log.csv beside the JSON files, a row appended (and flushed) as it comes.

    Opening rewrites them from the rows the run already has (a resumed run's), so they always
    hold what .hist.json and .log.json hold; a row is appended with one write, so a kill leaves
    whole lines.
    """

    def __init__(self, paths, columns, rows_so_far):
        self.columns = columns
        self.streams = {}
        for kind, path in paths.items():
            header_and_rows = io.StringIO()
            writer = csv.writer(header_and_rows)
            writer.writerow(columns[kind])
            writer.writerows([[csv_value(row.get(column)) for column in columns[kind]] for row in rows_so_far[kind]])
            run_files.write_atomically(path, header_and_rows.getvalue().encode("utf-8"))
            # Opened once, never through a link put at the path: a row never goes outside the log dir.
            self.streams[kind] = os.fdopen(run_files.open_for_appending(path), "a", encoding="utf-8", newline="")

    def _append(self, kind, row):
        line = io.StringIO()
        csv.writer(line).writerow([csv_value(row.get(column)) for column in self.columns[kind]])
        self.streams[kind].write(line.getvalue())
        self.streams[kind].flush()

    def add_generation(self, row):
        self._append("generation", row)

    def add_evaluation(self, row):
        self._append("evaluation", row)

    def close(self):
        for stream in self.streams.values():
            stream.close()


def csv_value(value):
    """A cell: numbers as Python prints them (repr, so they read back equal), None as empty."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return repr(value) if isinstance(value, float) else value


class TensorBoardSink:
    """Scalars under log/tensorboard/RUN: `train/COLUMN` per generation, `eval/COLUMN` per evaluation,
    the generation as the step. A resumed run drops what an earlier invocation wrote past its
    checkpoint (purge_step), so the curves have no doubled generations."""

    SKIPPED = ("generation",)

    def __init__(self, directory, first_generation):
        from tensorboardX import SummaryWriter  # imported only when asked for

        self.writer = SummaryWriter(logdir=directory, purge_step=first_generation or None, flush_secs=10)

    def _add(self, prefix, row):
        for column, value in row.items():
            if column in self.SKIPPED or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if math.isfinite(value):
                self.writer.add_scalar("%s/%s" % (prefix, column), value, global_step=row["generation"])
        self.writer.flush()

    def add_generation(self, row):
        self._add("train", row)

    def add_evaluation(self, row):
        self._add("eval", row)

    def close(self):
        self.writer.close()


LOGGERS = ("csv", "tensorboard")  # --logger's choices


def sink_paths(settings):
    """Every file or directory a sink may write for the run `settings` describes, with a name of its own
    (for --fresh, which sets them aside in one directory)."""
    paths = {os.path.join(settings.log_dir, settings.run_name + suffix): settings.run_name + suffix
             for suffix in CSV_SUFFIXES.values()}
    paths[os.path.join(settings.log_dir, TENSORBOARD_DIRECTORY, settings.run_name)] = TENSORBOARD_DIRECTORY
    return paths


def open_sinks(loggers, settings, columns, rows_so_far, generations_before):
    """The progress line and the loggers `loggers` names, for the run `settings` describes;
    `rows_so_far` and `generations_before` are what earlier invocations of a resumed run recorded."""
    sinks = [ProgressLine(settings)]
    name = settings.run_name
    if "csv" in loggers:
        sinks.append(CsvSink({kind: os.path.join(settings.log_dir, name + suffix) for kind, suffix in CSV_SUFFIXES.items()},
                             columns, rows_so_far))
    if "tensorboard" in loggers:
        sinks.append(TensorBoardSink(os.path.join(settings.log_dir, TENSORBOARD_DIRECTORY, name), generations_before))
    return sinks
