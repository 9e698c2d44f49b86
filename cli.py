"""What the command lines (train.py, model.py, plot_progress.py) share: one-line usage errors, one reader
for the JSON files a user names, and Ctrl-C / SIGTERM handling.

A command imports this module first, so it imports nothing slow itself (argparse and json are
loaded when first used): the moment before a stop signal is handled is as short as it can be.
"""

import errno
import os
import signal
import stat
import sys

# The largest network's parameter file is under 1 MB and a long run's history a few MB: 64 MiB is
# generous for any real file, and it bounds what a wrong path (a disk image, /dev/zero) can cost.
MAX_JSON_BYTES = 64 * 1024 * 1024
_READ_CHUNK_BYTES = 1024 * 1024
# What an error quotes of a value (a path, a name, a number) and the longest error line: enough to recognise
# what was refused, never a flood (an argument can be 128 kB, a damaged file's value any size).
QUOTE_LIMIT = 200
PATH_LIMIT = 1024
LINE_LIMIT = 4096


def _one_line_error_parser():
    import argparse

    class OneLineErrorParser(argparse.ArgumentParser):
        """argparse, but a mistake is one line that points at --help instead of the whole usage; exit status 2."""

        def error(self, message):
            # argparse quotes a refused value whole (`invalid int value: '999...'`): the line is bounded here.
            self.exit(2, "error: %s (see python %s --help)\n" % (shortened(message, LINE_LIMIT), self.prog))

        def parse_known_args(self, args=None, namespace=None):
            parsed, extras = super().parse_known_args(args, namespace)
            # argparse drops a value of "--" (`--episodes=--`) and stores [], which no `type` ever saw.
            for action in self._actions:
                if action.nargs is None and action.type is not None and getattr(parsed, action.dest, None) == [] \
                        and action.default != []:
                    self.error("argument %s: expected one value" % "/".join(action.option_strings or [action.dest]))
            return parsed, extras

    OneLineErrorParser.__module__, OneLineErrorParser.__qualname__ = __name__, "OneLineErrorParser"
    return OneLineErrorParser


def __getattr__(name):
    """cli.OneLineErrorParser, made (and argparse imported) on first use."""
    if name == "OneLineErrorParser":
        globals()[name] = _one_line_error_parser()
        return globals()[name]
    raise AttributeError("module %r has no attribute %r" % (__name__, name))


class InputFileError(ValueError):
    """A file named on the command line cannot be read as the JSON document asked for; the message is one line."""


def shown(path):
    """`path` as an error message shows it: as given, or quoted when it holds a line break or other control;
    one longer than PATH_LIMIT characters (no real path is) cut, as shortened() cuts it."""
    text = os.fsdecode(path)
    if any(not character.isprintable() for character in text):
        return quoted(text, PATH_LIMIT)
    return shortened(text, PATH_LIMIT)


def shortened(text, limit=LINE_LIMIT):
    """`text` if it has at most `limit` characters, else its first `limit` and how long it was."""
    return text if len(text) <= limit else "%s... (%d characters in all)" % (text[:limit], len(text))


def quoted(value, limit=QUOTE_LIMIT):
    """repr(value) in at most about `limit` characters, for an error that quotes what it refused: a longer
    string, list or number is cut (its repr is never built whole: a damaged file's may be gigabytes)."""
    if isinstance(value, (str, bytes)):
        text = repr(value[:limit])
        return text if len(value) <= limit and len(text) <= limit else "%s... (%d characters in all)" % (
            text[:limit], len(value))
    import reprlib

    short = reprlib.Repr()
    short.maxstring = short.maxother = short.maxlong = limit
    try:
        text = short.repr(value)
    except ValueError:  # an integer past sys.get_int_max_str_digits(), which not even repr() shows
        return "an integer of more than %d digits" % sys.get_int_max_str_digits()
    return shortened(text, limit)


def _limit_text(limit):
    return "%d MiB" % (limit // 2**20) if limit % 2**20 == 0 else "%d-byte" % limit


def kind_of(mode):
    """What a file of `mode` (an st_mode) is, for a message that refuses it: "a FIFO (named pipe)" and so on."""
    for test, kind in ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISLNK, "a symbolic link"), (stat.S_ISREG, "a regular file")):
        if test(mode):
            return kind
    return "not a regular file"


def _check_regular(path, mode, size, advice, limit):
    if stat.S_ISDIR(mode):
        raise InputFileError("%s is a directory; %s" % (shown(path), advice))
    if not stat.S_ISREG(mode):
        raise InputFileError("%s is %s, not a regular file; %s" % (shown(path), kind_of(mode), advice))
    if size > limit:
        raise InputFileError("%s is %d bytes, over the %s limit of a file read here; %s"
                             % (shown(path), size, _limit_text(limit), advice))


def read_json_file(path, what, limit=MAX_JSON_BYTES):
    """The parsed JSON document in the regular file `path`; InputFileError, with a one-line message that
    ends in what to do ("give the path of `what`"), for anything else (read_regular_file says what
    is refused before parsing). Invalid UTF-8, invalid JSON, an integer past Python's digit limit
    and nesting deeper than the parser's recursion limit are one-line errors too.
    """
    return _decode_json(path, read_regular_file(path, what, limit), what)


def read_regular_file(path, what, limit, advice=None):
    """The bytes of the regular file `path`, at most `limit` of them; InputFileError in one line otherwise,
    ending in `advice` (by default: give the path of `what`).

    The path is looked at before it is opened, so a FIFO, a device or a directory is refused
    without blocking, and a file over `limit` bytes without reading it; the open does not block
    either (a FIFO swapped in after the look), and at most `limit` bytes are read whatever the file
    claims.
    """
    advice = advice or "give the path of " + what
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise InputFileError("%s: no such file; %s" % (shown(path), advice)) from None
    except NotADirectoryError:
        raise InputFileError("%s: a part of the path is a file, not a directory; %s" % (shown(path), advice)) from None
    except (OSError, ValueError) as error:  # ValueError: a NUL byte in the path
        raise InputFileError("cannot read %s (%s); %s"
                             % (shown(path), getattr(error, "strerror", None) or error, advice)) from None
    _check_regular(path, info.st_mode, info.st_size, advice, limit)
    try:
        handle = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0))
    except OSError as error:
        reason = "a FIFO with no writer" if error.errno == errno.ENXIO else error.strerror
        raise InputFileError("cannot read %s (%s); %s" % (shown(path), reason, advice)) from None
    try:
        opened = os.fstat(handle)
        _check_regular(path, opened.st_mode, opened.st_size, advice, limit)  # replaced since the look above
        chunks, total = [], 0
        while total <= limit:
            chunk = os.read(handle, min(_READ_CHUNK_BYTES, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    except OSError as error:
        raise InputFileError("cannot read %s (%s); %s" % (shown(path), error.strerror, advice)) from None
    finally:
        os.close(handle)
    if total > limit:
        raise InputFileError("%s grew past the %s limit of a file read here while it was read; %s"
                             % (shown(path), _limit_text(limit), advice))
    return b"".join(chunks)


def _decode_json(path, data, what):
    import json

    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise InputFileError("%s is not JSON (not UTF-8 text: byte %d is 0x%02x); give the path of %s"
                             % (shown(path), error.start, data[error.start], what)) from None
    if not text.strip():
        raise InputFileError("%s is not JSON (the file is empty); give the path of %s" % (shown(path), what))
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise InputFileError("%s is not JSON (%s); give the path of %s" % (shown(path), error, what)) from None
    except ValueError:  # an integer literal past sys.get_int_max_str_digits()
        raise InputFileError("%s holds an integer too long to read (over Python's %d-digit limit); give the path "
                             "of %s" % (shown(path), sys.get_int_max_str_digits(), what)) from None
    except RecursionError:
        raise InputFileError("%s nests lists or objects too deeply to read; give the path of %s"
                             % (shown(path), what)) from None
    except MemoryError:
        raise InputFileError("%s is too large to hold in memory once parsed; give the path of %s"
                             % (shown(path), what)) from None


# Ctrl-C and SIGTERM: one line and no traceback at every moment, and no half-written file.
#
# From the first line of a command (stop_quietly_while_starting) until its main() runs, a stop signal
# ends the process at once: nothing has been written yet. While main() runs (run_command), it raises
# Stopped where the program is, so `finally` blocks remove temporaries, except inside
# `with deferred_stop():`, which holds it back until the block's end: the bookkeeping of a temporary
# file (create it and remember its name; rename or delete it) is never cut in half. A second signal
# while the first is being handled is ignored, so the clean-up itself is never interrupted.

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stopped(BaseException):
    """A stop signal arrived while main() ran; BaseException, so no `except Exception` swallows it."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def _signal_name(signum):
    return signal.Signals(signum).name


def _exit_at_once(signum, _frame):
    os.write(2, ("stopped: interrupted by %s\n" % _signal_name(signum)).encode())
    os._exit(128 + signum)


def _set_stop_handlers(handler):
    """`handler` for each stop signal, except one the process was started ignoring (nohup, `&` in a script):
    a stop handler installed before, found in its place, remembers which those were."""
    installed = signal.getsignal(STOP_SIGNALS[0])
    ignored = getattr(installed, "ignored", None)
    if ignored is None:
        ignored = frozenset(signum for signum in STOP_SIGNALS if signal.getsignal(signum) == signal.SIG_IGN)
    handler.ignored = ignored
    for signum in STOP_SIGNALS:
        if signum not in ignored:
            signal.signal(signum, handler)


def _exit_handler():
    def handler(signum, frame):
        _exit_at_once(signum, frame)

    return handler


def stop_quietly_while_starting():
    """A command's first call, before its slow imports: a stop signal ends it with one line, status 128 + signal."""
    _set_stop_handlers(_exit_handler())


class _StopWhileRunning:
    """The stop handler while main() runs: it raises Stopped where the program is, or, inside
    deferred_stop blocks, once the outermost ends. It is the installed handler itself that holds
    this state, so there is none at module level."""

    def __init__(self):
        self.deferring = 0
        self.pending = None
        self.raised = False
        self.ignored = None

    def __call__(self, signum, _frame):
        if self.raised:
            return
        if self.deferring:
            if self.pending is None:
                self.pending = signum
            return
        raise self.stopping(signum)

    def stopping(self, signum):
        """Stopped(signum), to raise; from now on a later signal is ignored and so is an error in a __del__ of an
        object the stop cut short in its constructor (a pybullet client): the stop's one line is all that is said."""
        self.raised = True
        sys.unraisablehook = lambda _unraisable: None
        return Stopped(signum)


class deferred_stop:  # noqa: N801  (used as `with cli.deferred_stop():`, like a function)
    """A stop signal inside the block takes effect at its end (as Stopped), not in its middle."""

    def __enter__(self):
        self.handler = signal.getsignal(STOP_SIGNALS[0])
        if isinstance(self.handler, _StopWhileRunning):
            self.handler.deferring += 1
        return self

    def __exit__(self, *_exception):
        handler = self.handler
        if not isinstance(handler, _StopWhileRunning):
            return False
        handler.deferring -= 1
        if not handler.deferring and handler.pending is not None and not handler.raised:
            pending, handler.pending = handler.pending, None
            raise handler.stopping(pending)
        return False


def run_command(main, argv=None):
    """main(argv)'s exit status; a stop signal while it runs ends it through its `finally` blocks with one
    `stopped:` line and status 128 + signal number, and a closed stdout (`| head`) ends it quietly."""
    _set_stop_handlers(_StopWhileRunning())
    try:
        try:
            status = main(argv)
            sys.stdout.flush()
        except Stopped as stop:
            status = 128 + stop.signum
            os.write(2, ("stopped: interrupted by %s\n" % _signal_name(stop.signum)).encode())
        except BrokenPipeError:  # the reader of stdout went away: nothing more to say to it
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            status = 1
    finally:
        stop_quietly_while_starting()  # what is left is exiting: a signal now just ends it
    return status
