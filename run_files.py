"""The files a training run keeps in log/, and writing them so that a kill never tears one.

Names follow estool: `{game}.{optimizer}.{num_episode}.{popsize}` (`.seed{S}` after it when the
run seed is not 0, or the name --run_name gives) plus
  .json       current distribution mean (the policy being trained)
  .best.json  best evaluated parameters and their score
  .hist.json  one row per generation
  .log.json   one row per evaluation of the mean
  .state.pkl  checkpoint for --resume (the optimizer's state, how many rows the run has)
  .rows.jsonl every row above, appended as it comes: what a resume takes its rows from
log/README.md describes every field.
"""

import errno
import fcntl
import hashlib
import importlib
import io
import json
import math
import os
import pickle
import shutil
import socket
import tempfile
import time

import cli

SUFFIXES = {
    "current": ".json",
    "best": ".best.json",
    "history": ".hist.json",
    "evaluations": ".log.json",
    "checkpoint": ".state.pkl",
    "journal": ".rows.jsonl",
}


TEMPORARY_PREFIX = ".tmp-"
TEMPORARY_SUFFIX = ".partial"  # so a half-written file never matches `*.hist.json` or any pattern of finished ones


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used; the message says what to do."""


def run_name(game, optimizer, num_episode, popsize, seed=0):
    """estool's `{game}.{optimizer}.{num_episode}.{popsize}`, `.seed{seed}` after it unless the seed is 0.

    A game id such as `module:EnvId` becomes `module_EnvId`: names are safe on every filesystem.
    """
    name = "%s.%s.%d.%d" % (safe_file_name(game), optimizer, num_episode, popsize)
    return name if seed == 0 else "%s.seed%d" % (name, seed)


def safe_file_name(text):
    """`text` with every character but letters, digits, `.`, `_`, `+` and `-` made `_`."""
    return "".join(character if character.isascii() and (character.isalnum() or character in "._+-") else "_"
                   for character in text)


def lock_path(log_dir, name):
    """The file whose lock says a live run owns `name`'s files (it stays when the run ends)."""
    return os.path.join(log_dir, name + ".lock")


def run_paths(log_dir, name):
    """Every file of the run `name` in `log_dir`, by role."""
    return {role: os.path.join(log_dir, name + suffix) for role, suffix in SUFFIXES.items()}


def temporary_beside(path, suffix=TEMPORARY_SUFFIX):
    """(open descriptor, name) of a new empty file in `path`'s directory, to be renamed onto `path`.

    Its name is .tmp-BASENAME-RANDOM plus `suffix` (a writer that goes by the extension, such
    as ffmpeg, needs the target's extension after it).

    Its mode follows the umask like any new file (mkstemp's 0600 would hide logs from other users).
    """
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=directory, prefix=TEMPORARY_PREFIX + os.path.basename(path) + "-",
                                         suffix=suffix)
    os.chmod(temporary, 0o666 & ~_current_umask())
    return handle, temporary


def remove_unfinished_writes(paths):
    """Delete the temporary files an interrupted write_atomically left beside any of `paths`."""
    basenames_by_directory = {}
    for path in paths:
        basenames_by_directory.setdefault(os.path.dirname(os.path.abspath(path)), set()).add(os.path.basename(path))
    for directory, basenames in basenames_by_directory.items():
        for name in os.listdir(directory):
            # .tmp-BASENAME-RANDOM.partial, where mkstemp's RANDOM never holds a '-'
            if name.startswith(TEMPORARY_PREFIX) and name.endswith(TEMPORARY_SUFFIX) and \
                    name[len(TEMPORARY_PREFIX):-len(TEMPORARY_SUFFIX)].rpartition("-")[0] in basenames:
                os.unlink(os.path.join(directory, name))


def write_atomically(path, data, sync=True):
    """Write bytes to `path` via a temporary file and a rename: readers, and a kill at any moment, see the old
    or the new file, never half of one. `sync` also has the data on disk before the rename (a power cut)."""
    handle, temporary = temporary_beside(path)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            if sync:
                os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


def _current_umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def json_safe(value):
    """`value` with numpy scalars and arrays made plain, and non-finite floats as None (strict JSON)."""
    if type(value) is float:  # the commonest case first: a table is mostly floats
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(key): json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    if hasattr(value, "tolist"):
        plain = value.tolist()
        # A numeric array whose values are all finite is plain once listed (a parameter vector, every save).
        kind = getattr(getattr(value, "dtype", None), "kind", None)
        if kind in ("i", "u", "b"):
            return plain
        if kind == "f":
            flat = plain if getattr(value, "ndim", 0) == 1 else value.ravel().tolist()  # a vector is listed once
            if all(map(math.isfinite, flat)):
                return plain
        return json_safe(plain)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return value


def append_line(path, text):
    """Append one line to `path` with one write: a kill leaves whole lines, but perhaps a last one torn."""
    with open(path, "a", encoding="utf-8") as stream:
        stream.write(text + "\n")


def sync_file(path):
    """Have what was written to `path` on disk."""
    handle = os.open(path, os.O_RDONLY)
    try:
        os.fsync(handle)
    finally:
        os.close(handle)


def read_json_lines(path):
    """The JSON objects of `path`, one a line, up to the first line that is not one (a write a kill tore)."""
    documents = []
    with open(path, encoding="utf-8", errors="replace") as stream:
        for line in stream:
            try:
                document = json.loads(line)
            except ValueError:
                break
            if not line.endswith("\n") or not isinstance(document, dict):
                break
            documents.append(document)
    return documents


def write_json_lines(path, documents):
    write_atomically(path, "".join(json_line(document) + "\n" for document in documents).encode("utf-8"))


def json_line(document):
    return json.dumps(json_safe(document), allow_nan=False, separators=(",", ":"))


def write_json(path, document, sync=True):
    text = json.dumps(json_safe(document), allow_nan=False, separators=(",", ":"))
    write_atomically(path, text.encode("utf-8"), sync)


# --------------------------------------------------------------------------- checkpoints
#
# A checkpoint is a header line with a checksum of the rest, then a pickle. Loading one can never
# run code: the unpickler below builds only the classes a checkpoint of train.py holds (the
# optimizers of es.py and the pycma objects inside CMAES, train.Evolution, model's observation
# statistics, numpy arrays and generators), by their __new__ and state, never their __init__,
# and calls no function but numpy's own array and generator rebuilders.

CHECKPOINT_HEADER = b"train.py checkpoint v2 blake2b-128 "
CHECKPOINT_MAX_BYTES = 4 << 30

# Every class or function a checkpoint of ours names (pycma 4.x, numpy 2.x; `numpy.core` for numpy 1.x),
# besides pycma's classes, which vary with the run (its step-size rule, its sampler) and are all admitted.
CHECKPOINT_GLOBALS = frozenset("""
    train.Evolution model.ObservationStats model.ObservationNormalization
    es.CMAES es.PEPG es.OpenES es.SimpleGA es.SNES es.Adam es.SGD es.ClipUp es._GeneratorNormal
    cma.boundary_handler.BoundNone cma.boundary_handler.BoundTransform
    cma.evolution_strategy.CMAEvolutionStrategy cma.evolution_strategy._CMASolutionDict_functional
    cma.evolution_strategy._CMAStopDict cma.evolution_strategy._StopTolXStagnation
    cma.evolution_strategy._cc_from_c1 cma.evolution_strategy._pass cma.logger.CMADataLogger
    cma.optimization_tools.BestSolution cma.options_parameters.CMAOptions cma.options_parameters.CMAParameters
    cma.options_parameters.is_feasible cma.recombination_weights.RecombinationWeights
    cma.sampler.GaussFullSampler cma.sampler.GaussStandardConstant cma.sigma_adaptation.CMAAdaptSigmaCSA
    cma.transformations.DiagonalDecoding cma.transformations.GenoPheno cma.transformations.RoundIntegerVariables
    cma.utilities.utils.BlancClass cma.utilities.utils.DictFromTagsInString cma.utilities.utils.ElapsedWCTime
    cma.utilities.utils.MoreToWrite cma.utilities.utils.SolutionDict
    numpy.ndarray numpy.dtype numpy.linalg.eigh numpy.random._pcg64.PCG64 numpy.random.bit_generator.SeedSequence
    numpy._core.multiarray._reconstruct numpy._core.multiarray.scalar numpy._core.numeric._frombuffer
    numpy.core.multiarray._reconstruct numpy.core.multiarray.scalar numpy.core.numeric._frombuffer
    numpy.random._pickle.__generator_ctor numpy.random._pickle.__bit_generator_ctor
    numpy.random.bit_generator.__pyx_unpickle_SeedSequence
""".split())
# The only callables a checkpoint may call with its own arguments (pickle's REDUCE): numpy's rebuilders.
CHECKPOINT_REBUILDERS = frozenset("""
    numpy.dtype numpy._core.multiarray._reconstruct numpy._core.multiarray.scalar numpy._core.numeric._frombuffer
    numpy.core.multiarray._reconstruct numpy.core.multiarray.scalar numpy.core.numeric._frombuffer
    numpy.random._pickle.__generator_ctor numpy.random._pickle.__bit_generator_ctor
    numpy.random.bit_generator.__pyx_unpickle_SeedSequence
""".split())


# Objects of ours and pycma's are made by a builtin's __new__, which takes no action; a class with a __new__
# of its own (numpy's memmap opens a file) is never made from a checkpoint's arguments.
_PLAIN_NEW = (object.__new__, dict.__new__, list.__new__, set.__new__, tuple.__new__)


class _DataOnlyUnpickler(pickle._Unpickler):
    """pickle's own (pure-Python) unpickler with every way of running code closed but the allowed ones."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, stream, source):
        super().__init__(stream)
        self.source = source
        self.rebuilders = {}  # id(callable) -> its dotted name, for what find_class handed out

    def find_class(self, module, name):
        dotted = "%s.%s" % (module, name)
        pycma = module == "cma" or module.startswith("cma.")
        found = getattr(importlib.import_module(module), name, None) if dotted in CHECKPOINT_GLOBALS or pycma else None
        if found is None or (dotted not in CHECKPOINT_GLOBALS and not isinstance(found, type)):
            raise CheckpointError("%s needs %s, which no checkpoint of train.py holds: it is not ours (or was "
                                  "tampered with), refused without running it" % (self.source, dotted))
        if dotted in CHECKPOINT_REBUILDERS:
            self.rebuilders[id(found)] = dotted
        return found

    def load_reduce(self):
        if id(self.stack[-2]) not in self.rebuilders:
            raise CheckpointError("%s asks to call %r, which a checkpoint of train.py never does: refused"
                                  % (self.source, self.stack[-2]))
        super().load_reduce()

    def load_newobj(self):  # cls.__new__(cls, *args): no __init__ runs
        made = self.stack[-2]
        if not isinstance(made, type) or made.__new__ not in _PLAIN_NEW:
            raise CheckpointError("%s builds %r in a way no checkpoint of train.py does: refused" % (self.source, made))
        super().load_newobj()

    def refuse_instantiation(self):
        raise CheckpointError("%s calls a class's constructor, which a checkpoint of train.py never does: refused"
                              % self.source)

    dispatch[pickle.REDUCE[0]] = load_reduce
    dispatch[pickle.NEWOBJ[0]] = load_newobj
    dispatch[pickle.INST[0]] = refuse_instantiation
    dispatch[pickle.OBJ[0]] = refuse_instantiation
    dispatch[pickle.NEWOBJ_EX[0]] = refuse_instantiation


def load_data_only(data, source):
    """Unpickle `data` (from `source`, for messages) admitting only what a checkpoint of ours holds."""
    try:
        return _DataOnlyUnpickler(io.BytesIO(data), source).load()
    except CheckpointError:
        raise
    except (Exception, RecursionError) as error:  # truncated, or bytes that are no pickle
        raise CheckpointError("%s is damaged (%s): start over with --fresh" % (source, type(error).__name__)) from None


def write_checkpoint(path, checkpoint, sync=True):
    payload = pickle.dumps(checkpoint, protocol=pickle.HIGHEST_PROTOCOL)
    digest = hashlib.blake2b(payload, digest_size=16).hexdigest().encode("ascii")
    write_atomically(path, CHECKPOINT_HEADER + digest + b"\n" + payload, sync)


def read_checkpoint(path):
    """The checkpoint saved at `path`, its checksum verified (checkpoints older than the checksum have none);
    CheckpointError if it is missing, damaged, or anything but ours."""
    try:
        data = cli.read_regular_file(path, "a checkpoint written by train.py", CHECKPOINT_MAX_BYTES)
    except cli.InputFileError as error:
        raise CheckpointError(str(error)) from None
    if data.startswith(CHECKPOINT_HEADER):
        digest, _, payload = data[len(CHECKPOINT_HEADER):].partition(b"\n")
        if hashlib.blake2b(payload, digest_size=16).hexdigest().encode("ascii") != digest:
            raise CheckpointError("%s does not match its checksum (damaged or edited): start over with --fresh, or "
                                  "restore it from a backup" % path)
    elif data.startswith(b"\x80"):  # a pickle from before the header
        payload = data
    else:
        raise CheckpointError("%s is not a checkpoint of train.py: start over with --fresh" % path)
    checkpoint = load_data_only(payload, path)
    if not isinstance(checkpoint, dict):
        raise CheckpointError("%s is not a checkpoint of train.py: start over with --fresh" % path)
    return checkpoint


# --------------------------------------------------------------------------- owning a run's files


class RunLockedError(RuntimeError):
    """Another live process holds the run's lock; the message names it."""


class RunLock:
    """`NAME.lock` in the log dir, held with a POSIX record lock (fcntl) for the life of the run.

    The kernel (or the NFS lock manager) lets go of the lock when its process dies however it
    dies, so a killed run never blocks the next; the file itself stays, and says who held it last.
    """

    def __init__(self, path):
        self.path = path
        self.handle = None

    def acquire(self):
        handle = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.lockf(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            os.close(handle)
            if error.errno not in (errno.EACCES, errno.EAGAIN):
                raise RunLockedError("cannot lock %s (%s): put --log_dir on a filesystem with locks" % (
                    self.path, error.strerror)) from None
            raise RunLockedError("%s is in use by %s: wait for that run to end, stop it, or give this one another "
                                 "--run_name or --log_dir" % (os.path.dirname(self.path) or ".",
                                                             self._holder())) from None
        os.ftruncate(handle, 0)
        os.write(handle, ("pid %d on host %s since %s\n" % (os.getpid(), socket.gethostname(),
                                                              time.strftime("%Y-%m-%dT%H:%M:%S%z"))).encode())
        self.handle = handle
        return self

    def _holder(self):
        for _ in range(20):  # the holder writes its name right after it takes the lock
            try:
                with open(self.path, encoding="utf-8", errors="replace") as stream:
                    text = stream.read(200).strip()
            except OSError:
                text = ""
            if text:
                return "the run of " + text
            time.sleep(0.05)
        return "another run that is starting"

    def release(self):
        if self.handle is not None:
            os.close(self.handle)  # closing drops the lock
            self.handle = None


def set_aside(places, aside_directory):
    """Move every path of `places` (path: its name in `aside_directory`) that exists into `aside_directory`,
    replacing what it held; a directory left by an earlier set_aside whose files were never replaced is kept
    when there is nothing to move. True if anything moved."""
    existing = {path: name for path, name in places.items() if os.path.lexists(path)}
    if not existing:
        return False
    if os.path.isdir(aside_directory):
        shutil.rmtree(aside_directory)
    os.makedirs(aside_directory)
    for path, name in existing.items():
        os.replace(path, os.path.join(aside_directory, name))
    return True


def put_back(places, aside_directory):
    """Undo set_aside: move what `aside_directory` holds back to its place where nothing took it since."""
    if not os.path.isdir(aside_directory):
        return False
    for path, name in places.items():
        if os.path.lexists(os.path.join(aside_directory, name)) and not os.path.lexists(path):
            os.replace(os.path.join(aside_directory, name), path)
    shutil.rmtree(aside_directory, ignore_errors=True)
    return True
