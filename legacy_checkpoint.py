"""Convert a checkpoint of train.py's old pickle format (NAME.state.pkl) into a data-only NAME.ckpt.

    python legacy_checkpoint.py log/NAME.state.pkl --trust-this-file

Until v3, a checkpoint was a pickle, and reading a pickle runs whatever code it names: a file of
240 bytes could run a shell command on --resume. train.py no longer reads them. This is the one
place that still does, only when asked by name, and only for a file you wrote yourself: converting
a checkpoint someone else sent you runs their code. The NAME.ckpt written beside it holds only
data, and --resume continues the run from it, bit for bit as the old file would have.
"""

import dataclasses
import hashlib
import io
import os
import pickle
import sys

import cli
import run_files
import training.evolution
import training.settings

TRUST_FLAG = "--trust-this-file"
# Where the classes an old checkpoint names live now (train.py was split into training/).
MOVED = {("train", "Evolution"): ("training.evolution", "Evolution"), ("train", "Settings"): ("training.settings", "Settings")}


class _LegacyUnpickler(pickle.Unpickler):
    """pickle's own unpickler, with the classes that moved out of train.py found where they are now."""

    def find_class(self, module, name):
        return super().find_class(*MOVED.get((module, name), (module, name)))


def _unpickle(data):
    return _LegacyUnpickler(io.BytesIO(data)).load()


def read_legacy(path):
    """The dict an old checkpoint holds, its checksum verified where it has one (this runs the pickle)."""
    data = cli.read_regular_file(path, "a checkpoint of train.py's old format", run_files.CHECKPOINT_MAX_BYTES)
    if data.startswith(run_files.LEGACY_CHECKPOINT_HEADER):
        digest, _, payload = data[len(run_files.LEGACY_CHECKPOINT_HEADER):].partition(b"\n")
        if hashlib.blake2b(payload, digest_size=16).hexdigest().encode("ascii") != digest:
            raise cli.InputFileError("%s does not match its checksum (damaged or edited): it is not converted" % path)
    elif data.startswith(b"\x80"):  # a pickle from before the checksum line
        payload = data
    else:
        raise cli.InputFileError("%s is not a checkpoint in train.py's old pickle format" % path)
    try:
        checkpoint = _unpickle(payload)
        evolution = _unpickle(checkpoint["evolution"])
    except Exception as error:  # noqa: BLE001  (a damaged pickle fails in any way)
        raise cli.InputFileError("%s cannot be read (%s): it is not converted" % (path, type(error).__name__)) from None
    return checkpoint, evolution


def convert(path):
    """Write the data-only checkpoint of the old one at `path` beside it; returns the new file's path."""
    checkpoint, old_evolution = read_legacy(path)
    settings = training.settings.settings_from_checkpoint(checkpoint["settings"])
    game = training.settings.game_of(settings)
    evolution = training.evolution.new_evolution(settings, game)
    evolution.__dict__.update(vars(old_evolution))  # attributes added since that checkpoint keep their defaults
    converted = dict(checkpoint, evolution=evolution.state(), settings=dataclasses.asdict(settings))
    target = path[:-len(run_files.LEGACY_CHECKPOINT_SUFFIX)] + run_files.SUFFIXES["checkpoint"] \
        if path.endswith(run_files.LEGACY_CHECKPOINT_SUFFIX) else path + run_files.SUFFIXES["checkpoint"]
    run_files.write_checkpoint(target, converted)
    return target


def main(argv=None):
    parser = cli.OneLineErrorParser(prog="legacy_checkpoint.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="NAME.state.pkl, a checkpoint you wrote yourself with an older train.py")
    parser.add_argument(TRUST_FLAG, dest="trusted", action="store_true",
                        help="say that you wrote the file: reading it runs any code it holds")
    arguments = parser.parse_args(argv)
    if not arguments.trusted:
        print("error: reading %s runs any code it holds; if you wrote it yourself, add %s" % (
            arguments.checkpoint, TRUST_FLAG), file=sys.stderr)
        return 2
    print("warning: reading %s as a pickle: it runs whatever code the file names" % arguments.checkpoint,
          file=sys.stderr, flush=True)
    try:
        target = convert(arguments.checkpoint)
    except (cli.InputFileError, OSError, ValueError, KeyError, TypeError) as error:
        print("error: %s" % error, file=sys.stderr)
        return 2
    print("wrote %s: --resume continues the run from it (%s can go)" % (target, os.path.basename(arguments.checkpoint)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
