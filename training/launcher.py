"""What the launcher says when a job ended before its time: how many generations are saved, and the command
that goes on from there."""

import json
import shlex

import run_files


def saved_generations(checkpoint):
    """How many generations the checkpoint at `checkpoint` holds, or None if there is none to read."""
    try:
        saved = run_files.read_checkpoint(checkpoint)
    except (OSError, run_files.CheckpointError):
        return None
    except Exception:  # a damaged file: the resume will say what is wrong with it
        return None
    rows = saved.get("rows")
    if isinstance(rows, dict) and isinstance(rows.get("history"), int):
        return rows["history"]
    if isinstance(saved.get("history_rows"), list):
        return len(saved["history_rows"])
    return None


def generations_in_mean_file(path):
    """How many generations the mean in the run's NAME.json at `path` follows, or None if it cannot be read. The
    master writes it just after the checkpoint, so a kill between the two leaves it one generation behind."""
    try:
        with open(path, encoding="utf-8") as stream:
            generation = json.load(stream).get("generation")
    except (OSError, ValueError, AttributeError):  # missing, damaged, not a document of ours
        return None
    return generation if isinstance(generation, int) and generation > 0 else None


def resume_arguments(argv, resume=True):
    """train.py's arguments `argv` without --fresh or --resume (nor the 0|1 after one), and with --resume if
    `resume`: what continues the run `argv` started, or starts it again."""
    words, skip_value = [], False
    for word in argv:
        if skip_value:
            skip_value = False
            if word.lower() in ("0", "1", "true", "false", "yes", "no", "on", "off"):
                continue
        if word in ("--fresh", "--resume"):
            skip_value = True
            continue
        if word.startswith(("--fresh=", "--resume=")):
            continue
        words.append(word)
    return words + (["--resume"] if resume else [])


def continue_command(argv, script="train.py", resume=True):
    """`python train.py ARGS --resume`, as a line to paste (see resume_arguments)."""
    return shlex.join(["python", script] + resume_arguments(argv, resume))


def saved_and_next(paths, argv, script, saved):
    """What a run that ended before its time left on disk and the command that goes on from there; `saved`, the
    generations in its checkpoint."""
    if not saved:
        return "no generation was saved; start again with: %s" % continue_command(argv, script, resume=False)
    # The generation that the file named holds; --resume takes the checkpoint, as new or one newer.
    return "generation %d is saved in %s; continue with: %s" % (
        (generations_in_mean_file(paths["current"]) or saved) - 1, paths["current"],
        continue_command(argv, script))
