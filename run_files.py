"""The files a training run keeps in log/, and writing them so that a kill never tears one.

Names follow estool: `{game}.{optimizer}.{num_episode}.{popsize}` (`.seed{S}` after it when the
run seed is not 0, or the name --run_name gives) plus
  .json       current distribution mean (the policy being trained)
  .best.json  best evaluated parameters and their score
  .hist.json  one row per generation
  .log.json   one row per evaluation of the mean
  .ckpt       checkpoint for --resume (the optimizer's state, how many rows the run has): data only
  .rows.jsonl every row above, appended as it comes: what a resume takes its rows from
log/README.md describes every field.
"""

import errno
import fcntl
import hashlib
import json
import math
import os
import shutil
import socket
import stat
import tempfile
import time

import numpy as np

import cli

SUFFIXES = {
    "current": ".json",
    "best": ".best.json",
    "history": ".hist.json",
    "evaluations": ".log.json",
    "checkpoint": ".ckpt",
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


LOCK_SUFFIX = ".lock"
ASIDE_SUFFIX = ".replaced"  # NAME.replaced/: where --fresh keeps the old run's files until the new one has a generation
JOURNAL_MAX_BYTES = 1 << 30  # a row is under 1 kB: a million generations, and a bound on what a wrong file costs


def lock_path(log_dir, name):
    """The file whose lock says a live run owns `name`'s files (it stays when the run ends)."""
    return os.path.join(log_dir, name + LOCK_SUFFIX)


def aside_path(log_dir, name):
    """The directory --fresh moves the old run's files into until the new run has saved a generation."""
    return os.path.join(log_dir, name + ASIDE_SUFFIX)


def is_real_directory(path):
    """True if `path` is a directory itself, not a symbolic link to one (which is never followed here)."""
    try:
        return stat.S_ISDIR(os.lstat(path).st_mode)
    except OSError:
        return False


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
    """Write bytes (or a list of bytes-like pieces, one after another) to `path` via a temporary file and a
    rename: readers, and a kill at any moment, see the old or the new file, never half of one. `sync` also has
    the data on disk before the rename (a power cut)."""
    handle, temporary = temporary_beside(path)
    try:
        with os.fdopen(handle, "wb") as stream:
            for piece in ([data] if isinstance(data, (bytes, bytearray, memoryview)) else data):
                stream.write(piece)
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


def open_for_appending(path):
    """A descriptor appending to the regular file `path` (made if missing), never through a symbolic link
    and without blocking on a FIFO put there; OSError, naming `path`, for anything else at that path."""
    try:
        handle = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC,
                         0o666)
    except OSError as error:
        if error.errno == errno.ELOOP:
            raise OSError(errno.ELOOP, "it is a symbolic link, which is never followed", path) from None
        if error.errno == errno.ENXIO:  # a FIFO no one reads
            raise OSError(errno.ENXIO, "it is a FIFO, not a regular file", path) from None
        raise
    if not stat.S_ISREG(os.fstat(handle).st_mode):
        os.close(handle)
        raise OSError(errno.EINVAL, "it is not a regular file", path)
    os.set_blocking(handle, True)
    return handle


class LineAppender:
    """Lines appended to one file through a descriptor opened once: what is put at its path later (a symbolic
    link to a file elsewhere) is never written through. reopen() after the file is replaced on purpose."""

    def __init__(self, path):
        self.path = path
        self.handle = None

    def reopen(self):
        self.close()
        self.handle = open_for_appending(self.path)

    def append(self, text):
        """One line, with one write: a kill leaves whole lines, but perhaps a last one torn."""
        if self.handle is None:
            self.reopen()
        data = (text + "\n").encode("utf-8")
        while data:
            data = data[os.write(self.handle, data):]

    def sync(self):
        if self.handle is not None:
            os.fsync(self.handle)

    def close(self):
        if self.handle is not None:
            os.close(self.handle)
            self.handle = None


def sync_file(path):
    """Have what was written to `path` on disk."""
    handle = os.open(path, os.O_RDONLY)
    try:
        os.fsync(handle)
    finally:
        os.close(handle)


def read_json_lines(path, advice, limit=JOURNAL_MAX_BYTES):
    """The JSON objects of `path`, one a line, up to the first line that is not one (a write a kill tore).

    The file is read as every input is (cli.read_regular_file): a regular file of at most `limit` bytes,
    opened without blocking; cli.InputFileError, ending in `advice`, otherwise.
    """
    lines = cli.read_regular_file(path, "a run's journal", limit, advice).split(b"\n")
    documents = []
    for line in lines[:-1]:  # the last is what follows the last line break: a torn line, or nothing
        try:
            document = json.loads(line.decode("utf-8", errors="replace"))
        except (ValueError, RecursionError):  # RecursionError: nesting no row of ours has
            break
        if not isinstance(document, dict):
            break
        documents.append(document)
    return documents


def read_journal(path, advice):
    """{"generation": [...], "evaluation": [...]}: the named rows of a run's journal (NAME.rows.jsonl, whose lines
    are `{"generation": ROW}` or `{"evaluation": ROW}`), in order, read as read_json_lines reads them."""
    documents = read_json_lines(path, advice)
    return {kind: [document[kind] for document in documents if isinstance(document.get(kind), dict)]
            for kind in ("generation", "evaluation")}


def write_json_lines(path, documents):
    write_atomically(path, "".join(json_line(document) + "\n" for document in documents).encode("utf-8"))


def json_line(document):
    return json.dumps(json_safe(document), allow_nan=False, separators=(",", ":"))


def write_json(path, document, sync=True):
    text = json.dumps(json_safe(document), allow_nan=False, separators=(",", ":"))
    write_atomically(path, text.encode("utf-8"), sync)


# --------------------------------------------------------------------------- checkpoints
#
# A checkpoint is data only: a line naming the format, a line with a checksum and the JSON's length,
# then a JSON document (the settings, counters, and plain_state's trees of the optimizer), then the raw
# little-endian bytes of the arrays the JSON describes ({"[array]": k} stands for the k-th). Reading one
# parses JSON and copies numbers out of bytes: nothing in it can name a class, a function or a file.

CHECKPOINT_MAGIC = b"train.py checkpoint v3 json+arrays\n"
CHECKPOINT_MAX_BYTES = 4 << 30
# Every array dtype a checkpoint may hold: booleans, integers and floats, little-endian.
CHECKPOINT_DTYPES = frozenset(("|b1", "|i1", "<i2", "<i4", "<i8", "|u1", "<u2", "<u4", "<u8", "<f4", "<f8"))
ARRAY_MARK = "[array]"  # {"[array]": k} stands for the k-th array: no setting or attribute has that name
# The pickled checkpoints of train.py before v3: recognised to be refused, never read.
LEGACY_CHECKPOINT_HEADER = b"train.py checkpoint v2 blake2b-128 "
LEGACY_CHECKPOINT_SUFFIX = ".state.pkl"


def legacy_checkpoint_path(log_dir, name):
    """Where the run `name` kept its checkpoint in the pickle format before v3 (refused; --fresh sets it aside)."""
    return os.path.join(log_dir, name + LEGACY_CHECKPOINT_SUFFIX)


def legacy_refusal(path):
    """Why a checkpoint of the old pickle format is not read, and what to do."""
    return ("%s is a checkpoint in train.py's old pickle format, which can run code when read, so it is not read: "
            "start over with --fresh (the run's .json files still replay with model.py)" % path)


def checkpoint_chunks(document):
    """The bytes of a checkpoint holding `document` (JSON-able values and numpy arrays, nested), as pieces to
    write one after another: the arrays' own memory, not copies (a full covariance may be megabytes)."""
    arrays, blocks, offset = [], [], 0

    def lifted(value):
        if isinstance(value, np.ndarray):
            # Its memory order is kept: BLAS may round a product of Fortran-ordered arrays differently.
            fortran = value.ndim > 1 and value.flags.f_contiguous and not value.flags.c_contiguous
            array = value.astype(value.dtype.newbyteorder("<"), copy=False)
            if array.dtype.str not in CHECKPOINT_DTYPES:
                raise TypeError("a checkpoint cannot hold an array of %s" % value.dtype)
            nonlocal offset
            arrays.append({"dtype": array.dtype.str, "shape": list(array.shape), "offset": offset,
                           "order": "F" if fortran else "C"})
            blocks.append(memoryview(np.ascontiguousarray(array.T if fortran else array)).cast("B"))
            offset += blocks[-1].nbytes
            return {ARRAY_MARK: len(arrays) - 1}
        if isinstance(value, dict):
            return {key: lifted(item) for key, item in value.items()}
        if isinstance(value, (list, tuple)):
            return [lifted(item) for item in value]
        if isinstance(value, np.generic):
            return value.item()
        return value

    text = json.dumps({"document": lifted(document), "arrays": arrays}, separators=(",", ":")).encode("utf-8")
    digest = hashlib.blake2b(text, digest_size=16)
    for block in blocks:
        digest.update(block)
    return [CHECKPOINT_MAGIC + ("%s %d\n" % (digest.hexdigest(), len(text))).encode("ascii"), text] + blocks


def encode_checkpoint(document):
    """The bytes of a checkpoint holding `document`, whole."""
    return b"".join(checkpoint_chunks(document))


def decode_checkpoint(data, source):
    """The document of the checkpoint bytes `data` (from `source`, for messages); CheckpointError if they are
    damaged, of the old pickle format, or anything but a checkpoint of ours."""
    if data.startswith(LEGACY_CHECKPOINT_HEADER) or data.startswith(b"\x80"):
        raise CheckpointError(legacy_refusal(source))
    if not data.startswith(CHECKPOINT_MAGIC):
        raise CheckpointError("%s is not a checkpoint of train.py: start over with --fresh" % source)
    line, _, body = data[len(CHECKPOINT_MAGIC):].partition(b"\n")
    digest, _, length = line.partition(b" ")
    if hashlib.blake2b(body, digest_size=16).hexdigest().encode("ascii") != digest:
        raise CheckpointError("%s does not match its checksum (damaged or edited): start over with --fresh, or "
                              "restore it from a backup" % source)
    damaged = "%s is damaged or not ours (%%s): start over with --fresh" % source
    try:
        text_length = int(length)
        parsed = json.loads(body[:text_length])
        blob = memoryview(body)[text_length:]
        arrays = [_array_from(blob, description) for description in parsed["arrays"]]
        return _with_arrays(parsed["document"], arrays)
    except (ValueError, TypeError, KeyError, IndexError, RecursionError, OverflowError, MemoryError) as error:
        raise CheckpointError(damaged % type(error).__name__) from None


def _array_from(blob, description):
    dtype, shape, offset, order = (description[key] for key in ("dtype", "shape", "offset", "order"))
    if dtype not in CHECKPOINT_DTYPES or not all(isinstance(size, int) and size >= 0 for size in shape) \
            or not isinstance(offset, int) or offset < 0 or order not in ("C", "F"):
        raise ValueError("an array description is not one of ours")
    count = math.prod(shape)
    itemsize = np.dtype(dtype).itemsize
    if offset + count * itemsize > len(blob):
        raise ValueError("an array runs past the end of the file")
    stored = np.frombuffer(blob, dtype=dtype, count=count, offset=offset).reshape(shape, order=order)
    # A copy of its own (writable, the file's bytes let go), in its memory order and this machine's byte order.
    return stored.astype(stored.dtype.newbyteorder("="), order="K")


def _with_arrays(value, arrays):
    if isinstance(value, dict):
        if len(value) == 1 and ARRAY_MARK in value:
            return arrays[value[ARRAY_MARK]]
        return {key: _with_arrays(item, arrays) for key, item in value.items()}
    if isinstance(value, list):
        return [_with_arrays(item, arrays) for item in value]
    return value


def write_checkpoint(path, checkpoint, sync=True):
    write_atomically(path, checkpoint_chunks(checkpoint), sync)


def read_checkpoint(path):
    """The checkpoint saved at `path`, its checksum verified; CheckpointError if it is missing, damaged, of the
    old pickle format, or anything but ours."""
    try:
        data = cli.read_regular_file(path, "a checkpoint written by train.py", CHECKPOINT_MAX_BYTES)
    except cli.InputFileError as error:
        raise CheckpointError(str(error)) from None
    checkpoint = decode_checkpoint(data, path)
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
        handle = self._open()
        try:
            fcntl.lockf(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            holder = self._holder(handle) if error.errno in (errno.EACCES, errno.EAGAIN) else None
            os.close(handle)
            if holder is None:
                raise RunLockedError("cannot lock %s (%s): put --log_dir on a filesystem with locks" % (
                    self.path, error.strerror)) from None
            raise RunLockedError("%s is in use by %s: wait for that run to end, stop it, or give this one another "
                                 "--run_name or --log_dir" % (os.path.dirname(self.path) or ".", holder)) from None
        os.ftruncate(handle, 0)
        os.write(handle, ("pid %d on host %s since %s\n" % (os.getpid(), socket.gethostname(),
                                                              time.strftime("%Y-%m-%dT%H:%M:%S%z"))).encode())
        self.handle = handle
        return self

    def _open(self):
        """The lock file's descriptor, the file made if missing; RunLockedError unless it is a regular file
        (the next run truncates and writes it: a symbolic link there would have it overwrite the target)."""
        try:
            handle = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o666)
        except OSError as error:
            if error.errno not in (errno.ELOOP, errno.EISDIR, errno.ENXIO, errno.EOPNOTSUPP):
                raise
            handle = None
        if handle is not None:
            if stat.S_ISREG(os.fstat(handle).st_mode):
                return handle
            os.close(handle)
        try:
            kind = cli.kind_of(os.lstat(self.path).st_mode)
        except OSError:
            kind = "not a regular file"
        raise RunLockedError("%s is %s, not the plain file a run's lock is: remove it%s and start again" % (
            cli.shown(self.path), kind, " (what it points to is left alone)" if kind == "a symbolic link" else ""))

    def _holder(self, handle):
        """Who holds the lock, as the lock file `handle` (open, not locked by us) says."""
        for _ in range(20):  # the holder writes its name right after it takes the lock
            try:
                text = os.pread(handle, 200, 0).decode("utf-8", errors="replace").strip()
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
    remove_aside(aside_directory)
    os.makedirs(aside_directory)  # FileExistsError if a link or file is there (check_settings refuses that first)
    for path, name in existing.items():
        os.replace(path, os.path.join(aside_directory, name))
    return True


def put_back(places, aside_directory):
    """Undo set_aside before the new run has a generation: move what `aside_directory` holds back to its place,
    over what the new run made there meanwhile (an empty journal, CSV headers: kept, the old journal would be
    lost and the old checkpoint could not resume). Nothing when it is a symbolic link: that is not the run's."""
    if not is_real_directory(aside_directory):
        return False
    for path, name in places.items():
        kept = os.path.join(aside_directory, name)
        if os.path.lexists(kept):
            if is_real_directory(path):  # the new run's tensorboard directory: a rename cannot replace it
                shutil.rmtree(path)
            os.replace(kept, path)
    remove_aside(aside_directory)
    return True


def remove_aside(aside_directory):
    """Delete the directory set_aside made, if it is one: a symbolic link there, and what it points to, stay."""
    if is_real_directory(aside_directory):
        shutil.rmtree(aside_directory, ignore_errors=True)
