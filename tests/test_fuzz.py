"""A seeded fuzz of model.py, plot_progress.py and train.py: bad files and nonsense numbers.

Every case must end with exit status 2 and exactly one `error: ` line on stderr (or, for an input
that happens to be valid, status 0, a clean stderr and a complete output file), no traceback, no
hang, and nothing half-written in its directory.

Hundreds of cases at about a second of imports each would take minutes, so each command has one
driver process (this file run as a script) that imports the command's module once and then forks
a child per case. The child runs the case as `python COMMAND.py ARGS` would: in the case's own
directory, stdin from /dev/null, stdout and stderr to files, through cli.run_command(main) (train.py:
train.main), exiting with its status; the driver keeps two children running at a time and kills
one that outlives its time limit. The train.py child replaces mpi.launch.run_under_mpiexec by a
stub that exits 99, so a value that check_settings lets through shows as a failure instead of
starting an MPI run.

FIFO and /dev/zero cases run as real processes (`python model.py ...`) below.
"""

import json
import os
import random
import resource
import signal
import stat
import sys
import time
import traceback

TESTS = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(TESTS)
CASE_TIMEOUT_S = 30
TRAIN_CASE_TIMEOUT_S = 10  # a refusal takes well under a second
NOT_REFUSED_STATUS = 99  # the train.py stub's: check_settings accepted the case
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------------------------
# The driver: `python tests/test_fuzz.py COMMAND CASES.json RESULTS.json`.

def _entry_point(command):
    """The function the child calls with argv, after the command's module is imported once here."""
    sys.path.insert(0, ROOT)
    import cli

    if command == "model":
        import model

        model.make_env(model.get_game("cartpole_swingup")).close()  # registers the envs once, for every child
        return lambda argv: cli.run_command(model.main, argv)
    if command == "plot_progress":
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.backends.backend_agg  # noqa: F401  (what every child would import again)
        import matplotlib.figure  # noqa: F401
        import matplotlib.ticker  # noqa: F401
        import io

        import numpy as np
        import plot_progress

        # Draw one figure here: matplotlib's first figure loads fonts and caches, which every child inherits.
        columns = {name: np.arange(3.0) for name in plot_progress.HISTORY_COLUMNS + ("eval_score",)}
        warm_up = plot_progress.Run("warm-up", "warm-up", {}, columns, {"generation": np.zeros(0),
                                                                       "elapsed_s": np.zeros(0),
                                                                       "eval_score": np.zeros(0)})
        plot_progress.plot_run(warm_up).savefig(io.BytesIO(), format="png", dpi=20)
        return lambda argv: cli.run_command(plot_progress.main, argv)
    if command == "train":
        import mpi.launch
        import train

        def refuse_to_launch(*_args, **_kwargs):
            sys.stderr.write("check_settings let this through: an MPI run would start\n")
            return NOT_REFUSED_STATUS

        mpi.launch.run_under_mpiexec = refuse_to_launch

        def no_process(*_args, **_kwargs):  # should train.py ever start its ranks another way
            raise RuntimeError("the fuzz lets no process start: check_settings let this through")

        import subprocess

        subprocess.Popen.__init__ = no_process
        os.execv = os.execve = os.execvp = os.posix_spawn = no_process
        return train.main
    raise SystemExit("unknown command %r" % command)


def _run_child(entry, case):
    status = 70
    try:
        os.chdir(case["cwd"])
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        for descriptor, name in ((1, "stdout"), (2, "stderr")):
            handle = os.open(os.path.join(case["capture"], name), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(handle, descriptor)
        # A value let through that sizes an array by it must fail here, not take the machine's memory.
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        with open("/proc/self/statm") as statm:
            used = int(statm.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
        resource.setrlimit(resource.RLIMIT_AS, (used + 3 * 2**30, hard))
        try:
            status = entry(case["argv"])
        except SystemExit as exit_request:  # as the interpreter ends `sys.exit(...)`
            code = exit_request.code
            if code is None:
                status = 0
            elif isinstance(code, int):
                status = code
            else:
                print(code, file=sys.stderr)
                status = 1
        except BaseException:  # as the interpreter reports an uncaught exception
            traceback.print_exc()
            status = 1
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(status & 0xFF)


def drive(command, cases_path, results_path, parallel=2):
    entry = _entry_point(command)
    with open(cases_path) as stream:
        cases = json.load(stream)
    results = [None] * len(cases)
    running = {}  # pid -> (case index, start time)
    next_case = 0
    while next_case < len(cases) or running:
        while next_case < len(cases) and len(running) < parallel:
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _run_child(entry, cases[next_case])
            running[pid] = (next_case, time.monotonic())
            next_case += 1
        for pid, (index, started) in list(running.items()):
            done, wait_status = os.waitpid(pid, os.WNOHANG)
            hung = False
            if not done:
                if time.monotonic() - started <= cases[index].get("timeout", CASE_TIMEOUT_S):
                    continue
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                hung, wait_status = True, 0
            del running[pid]
            results[index] = {"status": os.waitstatus_to_exitcode(wait_status), "hung": hung,
                              "seconds": round(time.monotonic() - started, 3)}
        time.sleep(0.002)
    with open(results_path, "w") as stream:
        json.dump(results, stream)


if __name__ == "__main__":
    drive(*sys.argv[1:4])
    sys.exit(0)


# ----------------------------------------------------------------------------------------------
# The tests.

import subprocess  # noqa: E402

import pytest  # noqa: E402

from conftest import assert_one_line_usage_error, run_script  # noqa: E402

GAME = "cartpole_swingup"


class Cases:
    """Cases of one command, each in a directory of its own holding its input files."""

    def __init__(self, base, command):
        self.base = base / command
        self.base.mkdir()
        self.command = command
        self.cases = []

    def add(self, category, argv_of, files=None, expect="error", outputs=(), timeout=CASE_TIMEOUT_S):
        """A case: `files` {name: bytes} are written to its directory; argv_of(directory) is its command line.

        expect: "error" (status 2), "ok" (status 0, `outputs` written and complete) or "either".
        """
        index = len(self.cases)
        directory = self.base / ("case%03d" % index)
        capture = self.base / ("capture%03d" % index)
        directory.mkdir()
        capture.mkdir()
        for name, content in (files or {}).items():
            (directory / name).write_bytes(content)
        self.cases.append({"category": category, "cwd": str(directory), "capture": str(capture),
                           "argv": [str(arg) for arg in argv_of(directory)], "expect": expect,
                           "outputs": list(outputs), "inputs": sorted(os.listdir(directory)), "timeout": timeout})

    def run(self, tmp_path):
        cases_path = tmp_path / (self.command + ".cases.json")
        results_path = tmp_path / (self.command + ".results.json")
        cases_path.write_text(json.dumps(self.cases))
        started = time.monotonic()
        driver = subprocess.run([sys.executable, __file__, self.command, str(cases_path), str(results_path)],
                                cwd=ROOT, capture_output=True, text=True,
                                timeout=60 + sum(case["timeout"] for case in self.cases))
        assert driver.returncode == 0, driver.stdout + driver.stderr
        results = json.loads(results_path.read_text())
        assert len(results) == len(self.cases)
        failures, by_category = [], {}
        for case, result in zip(self.cases, results):
            problem = check_case(case, result)
            counts = by_category.setdefault(case["category"], [0, 0])
            counts[0] += 1
            if problem:
                counts[1] += 1
                failures.append("%s %s: %s" % (case["category"], " ".join(case["argv"])[:160], problem))
        print("%s: %d cases in %.1f s; by category (cases, failures): %s"
              % (self.command, len(self.cases), time.monotonic() - started, by_category))
        return failures


def _output_is_complete(path):
    with open(path, "rb") as stream:
        head = stream.read(16)
    if path.endswith(".png"):
        return head.startswith(PNG_SIGNATURE)
    if path.endswith(".gif"):
        return head.startswith(b"GIF8")
    if path.endswith(".mp4"):
        return head[4:8] == b"ftyp"
    return len(head) > 0


def check_case(case, result):
    """What is wrong with a case's outcome, or None."""
    stderr = open(os.path.join(case["capture"], "stderr"), errors="replace").read()
    shown = " | ".join(stderr.strip().splitlines()[-3:])[:400]
    if result["hung"]:
        return "hung (killed after %d s)" % case["timeout"]
    status = result["status"]
    if "Traceback" in stderr:
        return "traceback: " + shown
    if status == NOT_REFUSED_STATUS:
        return "NOT REFUSED by train.py's check_settings"
    expected = {"error": (2,), "ok": (0,), "either": (0, 2)}[case["expect"]]
    if status not in expected:
        return "exit status %s, expected %s: %s" % (status, " or ".join(map(str, expected)), shown)
    lines = stderr.splitlines()
    if status == 2 and not (len(lines) == 1 and lines[0].startswith("error: ")):
        return "%d stderr lines, not one `error:` line: %s" % (len(lines), shown)
    if status == 0 and stderr:
        return "status 0 but stderr says: " + shown
    if status == 0 and not open(os.path.join(case["capture"], "stdout")).read().strip():
        return "status 0 but nothing on stdout (no episode, no summary)"
    present = set()
    for directory, _, names in os.walk(case["cwd"]):
        for name in names:
            relative = os.path.relpath(os.path.join(directory, name), case["cwd"])
            present.add(relative)
            if name.startswith(".tmp-"):
                return "a temporary file is left: " + relative
    allowed = set(case["inputs"]) | (set(case["outputs"]) if status == 0 else set())
    if present - allowed:
        return "files left: %s" % sorted(present - allowed)
    if status == 0:
        for output in case["outputs"]:
            path = os.path.join(case["cwd"], output)
            if not os.path.exists(path) or not _output_is_complete(path):
                return "status 0 but %s is missing or incomplete" % output
    return None


# ---- parameter files for model.py

def _dumps(document):
    return json.dumps(document).encode()


def parameter_files(rng):
    """(category, file bytes, expect) for model.py cartpole_swingup FILE."""
    import config

    game = config.GAMES[GAME]
    count = game.param_count

    def params(stdev=0.3, n=count):
        return [rng.gauss(0, stdev) for _ in range(n)]

    files = []
    add = lambda category, content, expect="error": files.append(  # noqa: E731
        (category, content if isinstance(content, bytes) else _dumps(content), expect))
    for _ in range(6):
        add("valid", rng.choice([lambda: {"params": params()}, lambda: [params(), rng.uniform(-1, 1)],
                                 lambda: params()])(), "ok")
    add("valid", [params(), "an estool score is shown, never used"], "ok")
    for _ in range(20):
        wrong = count + rng.choice([-1, 1]) * rng.randint(1, count + 5)
        wrong = max(wrong, 0) if wrong != count else count + 1
        add("wrong length", rng.choice([{"params": params(n=wrong)}, [params(n=wrong), 1.0], params(n=wrong)]))
    add("wrong length", [])
    add("wrong length", {"params": []})
    for content in ({"params": [params()]}, {"params": [[x] for x in params()]}, [params(), 1.0, 2.0],
                    {"params": {"a": 1}}, {"params": "0.1 0.2"}, {"params": None}, {"params": 3.0}, 3.0, "params",
                    None, True, {}, {"best": params()}, [[params()], 1.0],
                    {"params": [params()[:35], params()[:36]]}):
        add("wrong shape", content)
    for _ in range(12):
        values = params()
        values[rng.randrange(count)] = rng.choice(["0.5", None, True, False, [0.1], {"x": 1}, "", "NaN"])
        add("not a number", {"params": values})
    for digits in (310, 400, 4000, 4300, 4301, 5000, 20000):
        values = params()
        text = json.dumps({"params": values}).replace(json.dumps(values[0]),
                                                      rng.choice(["", "-"]) + "9" * digits, 1)
        add("huge int", text.encode())
    for depth in (10, 100, 900, 1000, 5000, 100000):
        add("deep nesting", ("[" * depth + "]" * depth).encode())
        add("deep nesting", ('{"params": ' + "[" * depth + "0.1" + "]" * depth + "}").encode())
    for token in ("NaN", "Infinity", "-Infinity", "1e400", "-1e999"):
        values = [json.dumps(x) for x in params()]
        values[rng.randrange(count)] = token
        add("NaN/Infinity", ('{"params": [' + ", ".join(values) + "]}").encode())
    for _ in range(25):
        text = _dumps(rng.choice([{"params": params()}, [params(), 1.0], params()]))
        add("truncated JSON", text[:rng.randrange(1, len(text) - 1)])
    for _ in range(12):
        junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 3000)))
        add("binary junk", b"\xff" + junk)
    add("binary junk", "[0.1]".encode("utf-16"))
    add("binary junk", b"\x00" * 1000)
    add("binary junk", _dumps({"params": params()})[:-2] + b"\xc3\x28]}")
    add("binary junk", b"\x89PNG\r\n\x1a\n" + bytes(100))
    for content in (b"", b" ", b"\n\n\t ", b"\xef\xbb\xbf"):
        add("empty", content)
    for _ in range(8):
        scale = rng.choice([1e300, 1e307, 1e308, 1.7e308])
        add("huge floats", {"params": [rng.choice([-1, 1]) * scale * rng.random() for _ in range(count)]}, "either")
    # tanh keeps an overflowed layer finite (tanh(inf) = 1): a replay or a refusal, never a traceback.
    add("huge floats", {"params": [1e308] * count}, "either")
    add("huge floats", {"params": [1e308, -1e308] * (count // 2) + [0.0] * (count % 2)}, "either")
    add("huge floats", {"params": [5e-324] * count}, "ok")  # subnormals: a valid, if silent, policy
    add("huge floats", {"params": [-1e-320] * count}, "ok")
    valid_network = config.network_of(game)
    small = dict(valid_network, hidden=[4])
    small_count = config.game_with_network(game, small).param_count
    add("network", {"params": params(n=small_count), "network": small}, "ok")
    add("network", {"params": params(), "network": valid_network}, "ok")
    for network in ("tanh", 5, None, [], [10], {}, dict(valid_network, hidden="10"), dict(valid_network, hidden=[-1]),
                    dict(valid_network, hidden=[0]), dict(valid_network, hidden=[10**9]),
                    dict(valid_network, hidden=[10**30]), dict(valid_network, hidden=[1.5]),
                    dict(valid_network, hidden=[True]), dict(valid_network, activation="swish"),
                    dict(valid_network, activation=None), dict(valid_network, output_noise="no"),
                    dict(valid_network, output_noise=[1, 0]), dict(valid_network, noise_bias="x"),
                    dict(valid_network, noise_bias=1e400), dict(valid_network, time_factor=1000),
                    dict(valid_network, time_factor=-1), dict(valid_network, time_factor=True),
                    dict(valid_network, time_factor="1000"), dict(valid_network, time_factor=1e3),
                    dict(valid_network, hidden=[4, 4])):
        add("network", {"params": params(), "network": network})
    mean, std = [0.0] * game.input_size, [1.0] * game.input_size
    add("observation_normalization", {"params": params(), "observation_normalization": {"mean": mean, "std": std}},
        "ok")
    add("observation_normalization", {"params": params(), "observation_normalization": None}, "ok")
    for normalization in ("z", 1, [], [mean, std], {}, {"mean": mean}, {"std": std}, {"mean": mean[:-1], "std": std},
                          {"mean": mean, "std": std + [1.0]}, {"mean": mean, "std": [0.0] * len(std)},
                          {"mean": mean, "std": [-1.0] * len(std)}, {"mean": ["a"] * len(mean), "std": std},
                          {"mean": [[0.0]] * len(mean), "std": std}, {"mean": mean, "std": [None] * len(std)},
                          {"mean": [1e400] * len(mean), "std": std}, {"mean": mean, "std": "1"},
                          {"mean": [10**400] * len(mean), "std": std}):
        add("observation_normalization", {"params": params(), "observation_normalization": normalization})
    # A std so small that every observation becomes infinite: refused by the policy's finiteness check.
    add("observation_normalization", {"params": params(),
                                      "observation_normalization": {"mean": mean, "std": [1e-320] * len(std)}})
    return files


@pytest.mark.slow
def test_fuzz_model_parameter_files_and_command_lines(tmp_path):
    rng = random.Random(20261216)
    cases = Cases(tmp_path, "model")
    for category, content, expect in parameter_files(rng):
        cases.add(category, lambda directory: [GAME, directory / "p.json", "--max_steps", "3"],
                  files={"p.json": content}, expect=expect)
    valid = _dumps({"params": [rng.gauss(0, 0.3) for _ in range(71)]})
    nonsense = ["0", "-1", "-7", "1000000000000", "-1000000000000", "1e308", "1e-320", "nan", "inf", "-inf", "abc",
                "", "1.5", "0x10", "9" * 5000, "10**12", " ", "--"]
    for flag in ("--episodes", "--max_steps", "--seed"):
        for value in nonsense:
            valid_value = (flag == "--seed" and value in ("0", "1000000000000")) or \
                          (flag == "--max_steps" and value == "-1")  # -1: the game's own episode length
            extra = [] if flag == "--max_steps" else ["--max_steps", "3"]
            cases.add("command line " + flag, lambda directory, flag=flag, value=value, extra=extra:
                      [GAME, directory / "p.json", flag + "=" + value] + extra,
                      files={"p.json": valid}, expect="ok" if valid_value else "error")
    cases.add("command line --seed", lambda directory: [GAME, directory / "p.json", "--seed", str(2**64),
                                                        "--max_steps", "3"], files={"p.json": valid})
    cases.add("command line --seed", lambda directory: [GAME, directory / "p.json", "--seed", str(2**64 - 1),
                                                        "--max_steps", "3"], files={"p.json": valid}, expect="ok")
    for argv_of in (lambda d: [], lambda d: [GAME], lambda d: ["no_such_game", d / "p.json"],
                    lambda d: ["", d / "p.json"], lambda d: [GAME, ""], lambda d: [GAME, d],
                    lambda d: [GAME, d / "p.json", "--record", d / "out.avi"],
                    lambda d: [GAME, d / "p.json", "--record", d / "p.json" / "out.gif"],
                    lambda d: [GAME, d / "p.json", "--record", d / "out.gif", "--render"],
                    lambda d: [GAME, d / "missing.json"], lambda d: [GAME, str(d / "p.json") + "\x01"],
                    lambda d: [GAME, d / "p.json", "--episodes"]):
        cases.add("command line", argv_of, files={"p.json": valid})
    cases.add("command line", lambda d: (d / "taken.gif").mkdir() or [GAME, d / "p.json", "--record", d / "taken.gif"],
              files={"p.json": valid})
    cases.add("record", lambda d: [GAME, d / "p.json", "--record", d / "out.gif", "--max_steps", "3"],
              files={"p.json": valid}, expect="ok", outputs=["out.gif"])
    cases.add("record", lambda d: [GAME, d / "p.json", "--record", d / "sub" / "out.mp4", "--max_steps", "3"],
              files={"p.json": valid}, expect="ok", outputs=["sub/out.mp4"])
    # Actions that become infinite mid-recording: an error, and no video under the name.
    overflowing = _dumps({"params": [rng.gauss(0, 0.3) for _ in range(71)],
                          "observation_normalization": {"mean": [0.0] * 5, "std": [1e-320] * 5}})
    for output in ("out.mp4", "out.gif"):
        cases.add("record", lambda d, output=output: [GAME, d / "p.json", "--record", d / output, "--max_steps", "3"],
                  files={"p.json": overflowing})
    failures = cases.run(tmp_path)
    assert not failures, "%d of %d cases failed:\n%s" % (len(failures), len(cases.cases), "\n".join(failures))


# ---- hist files for plot_progress.py

def _history(rng, generations=4):
    columns = ["generation", "elapsed_s", "fitness_mean", "fitness_min", "fitness_max", "sigma", "steps_per_s",
               "eval_score"]
    rows = [[g, 1.5 * (g + 1), rng.uniform(0, 10), rng.uniform(-5, 0), rng.uniform(10, 20), 0.1 / (g + 1),
             1000.0, rng.uniform(0, 10) if g % 2 else None] for g in range(generations)]
    return {"meta": {"run": "fuzz.cma.1.8", "game": {"env_id": "X-v0"}, "settings": {"optimizer": "cma"}},
            "columns": columns, "rows": rows}


def history_files(rng):
    """(category, {file name: bytes}, expect) for plot_progress.py RUN -o out.png."""
    files = []
    add = lambda category, content, expect="error", log=None: files.append(  # noqa: E731
        (category, dict({"run.hist.json": content if isinstance(content, bytes) else _dumps(content)},
                        **({"run.log.json": log if isinstance(log, bytes) else _dumps(log)} if log is not None
                           else {})), expect))
    add("valid", _history(rng), "ok")
    add("valid", dict(_history(rng), meta={}), "ok")
    # Several odd fields a case: each case draws a figure, the slow part.
    for meta in ([1, 2], "a string", 3, None, {"run": ""},
                 {"run": [1], "settings": "x", "game": [], "param_count": "many"},
                 {"run": "../../escape", "settings": {"num_worker": "8", "num_worker_trial": [4]},
                  "game": {"env_id": 5}, "param_count": 10**400},
                 {"run": "a\nb", "settings": {"num_worker": 1e308, "num_worker_trial": 1e308, "optimizer": True}}):
        add("meta", dict(_history(rng), meta=meta), "ok")
    for missing in ("generation", "elapsed_s", "fitness_mean", "fitness_min", "fitness_max", "sigma"):
        history = _history(rng)
        index = history["columns"].index(missing)
        history["columns"].pop(index)
        for row in history["rows"]:
            row.pop(index)
        add("missing column", history)
    for columns in ("generation", None, {}, [1, 2, 3, 4, 5, 6, 7, 8], [["generation"]] * 8,
                    ["generation"] * 8, [None] * 8):
        add("bad columns", dict(_history(rng), columns=columns))
    for rows in ("rows", None, {}, 5):
        add("bad rows", dict(_history(rng), rows=rows))
    add("no rows", dict(_history(rng), rows=[]))
    for _ in range(10):
        history = _history(rng)
        row = history["rows"][rng.randrange(len(history["rows"]))]
        kind = rng.choice(["short", "long", "not a list", "string", "list", "object", "huge int"])
        if kind == "short":
            row.pop()
        elif kind == "long":
            row.append(1.0)
        elif kind == "not a list":
            history["rows"][0] = {"generation": 0}
        elif kind == "huge int":
            row[rng.randrange(len(row))] = 10**400
        else:
            row[rng.randrange(len(row))] = {"string": "1.5", "list": [1.0], "object": {"x": 1}}[kind]
        add("bad row: " + kind, history)
    for value in (1e308, -1.7e308, 5e-324, None):
        history = _history(rng)
        for row in history["rows"]:
            for index in range(1, len(row)):
                if rng.random() < 0.5:
                    row[index] = value
        add("extreme values", history, "ok")
    for token in ("NaN", "-Infinity"):
        text = _dumps(_history(rng)).replace(b"1000.0", token.encode())
        add("NaN/Infinity", text, "ok")
    history = _history(rng)
    for row in history["rows"]:
        row[1] = None
    add("extreme values", history, "ok")
    text = _dumps(_history(rng))
    for _ in range(8):
        add("truncated JSON", text[:rng.randrange(1, len(text) - 1)])
    for _ in range(4):
        add("binary junk", b"\xfe" + bytes(rng.randrange(256) for _ in range(rng.randint(1, 2000))))
    add("empty", b"")
    add("huge int", text.replace(b"1000.0", b"9" * 5000, 1))
    add("deep nesting", b"[" * 100000 + b"]" * 100000)
    add("deep nesting", b'{"meta": ' + b"[" * 5000 + b"]" * 5000 + b', "columns": [], "rows": []}')
    good_log = {"columns": ["generation", "elapsed_s", "eval_score", "eval_std"], "rows": [[1, 3.0, 5.0, 1.0]]}
    add("evaluations", _history(rng), "ok", log=good_log)
    for log in (b"", b"[", {"columns": ["generation"], "rows": [[1]]}, {"columns": "x", "rows": []},
                dict(good_log, rows=[[1, 3.0]]), dict(good_log, rows=[["1", 3.0, 5.0, 1.0]]), b"\xff\xff"):
        add("evaluations", _history(rng), log=log)
    return files


@pytest.mark.slow
def test_fuzz_plot_progress_history_files_and_command_lines(tmp_path):
    rng = random.Random(1216)
    cases = Cases(tmp_path, "plot_progress")
    for category, files, expect in history_files(rng):
        cases.add(category, lambda d: [d / "run", "-o", d / "out.png", "--dpi", "20"], files=files, expect=expect,
                  outputs=["out.png"])
    valid = {"run.hist.json": _dumps(_history(rng))}
    for value in ("0", "-1", "9", "1001", "100000", "1000000000000", "1e308", "1e-320", "nan", "abc", "", "2.5"):
        cases.add("command line --dpi", lambda d, value=value: [d / "run", "-o", d / "out.png", "--dpi=" + value],
                  files=valid)
    cases.add("command line --dpi", lambda d: [d / "run", "-o", d / "out.png", "--dpi", "10"], files=valid,
              expect="ok", outputs=["out.png"])
    for argv_of in (lambda d: [d / "run", "-o", d / "out.xyz"],
                    lambda d: [d / "run", "-o", d / "run.hist.json" / "x.png"],
                    lambda d: [d / "nothing"], lambda d: ["--log_dir", d / "nowhere"], lambda d: [d / "empty"],
                    lambda d: [d / "run", "extra"], lambda d: [d / "run", "--dpi"], lambda d: ["-o"],
                    lambda d: [d / "run.best.json"], lambda d: [str(d / "run") + "\x01"],
                    lambda d: (d / "taken.png").mkdir() or [d / "run", "-o", d / "taken.png"]):
        cases.add("command line", argv_of, files=valid)
    failures = cases.run(tmp_path)
    assert not failures, "%d of %d cases failed:\n%s" % (len(failures), len(cases.cases), "\n".join(failures))


# ---- train.py: nonsense numbers only, each one check_settings must refuse before any MPI run

TRAIN_NONSENSE = {
    "-n": ["0", "-1", "1000000000000", "1e308", "abc", "", "2.5"],
    "-t": ["0", "-4", "1000000000000", "1e-320", "nan", "x"],
    "-e": ["0", "-1", "1000000000000", "1e308", "one"],
    "--eval_episodes": ["0", "-1", "1000000000000", "inf", "1.5"],
    "--eval_steps": ["-1", "-1000000000000", "1000000000000", "1e308", "abc"],
    "--sigma_init": ["0", "-0.1", "1e308", "1e-320", "nan", "inf", "-inf", "abc", ""],
    "--sigma_decay": ["0", "-1", "1.5", "nan", "inf", "1e308"],
    "--weight_decay": ["-1", "nan", "inf", "-1e308"],
    "--learning_rate": ["0", "-1", "nan", "inf", "-1e-320"],
    "--top_directions": ["0", "-1", "1.5", "nan", "inf", "-inf", "1e308", "abc"],
    "--sigma_alpha": ["-1", "1.5", "nan", "inf", "-inf", "1e308", "abc"],
    "--init_gain": ["-1", "101", "nan", "inf", "-inf", "1e308", "abc"],
    "--hidden_sigma": ["0", "1.5", "1e-320", "nan"],
    "--generations": ["0", "-1", "1000000000000000000000000", "1e308", "abc"],
    "--steps": ["0", "-1", "1000000000000000000000000", "1e308", "abc"],
    "--time_limit": ["0", "-1", "nan", "inf", "-1e-320", "1e308"],
    "--job_timeout": ["-1", "nan", "inf", "-1e308", "1e308", "1e-9", "0.5", "1e-320"],
    "--silence_timeout": ["-1", "nan", "inf", "1e308", "1e-9", "1", "1e-320"],
    "--target": ["nan", "inf", "-inf"],
    "--train_max_steps": ["0", "-1", "1000000000000000000000000", "1.5"],
    "--train_max_steps_final": ["0", "-1", "1000000000000000000000000", "1.5"],
    "--fall_penalty": ["nan", "inf", "-inf", "1e308"],
    "--progress_weight": ["-1", "nan", "inf", "1e308", "2"],  # 2: the fuzz game is no pybullet walker
    "-s": ["-1", "-1000000000000", "1e308", "abc"],
}
# What each flag needs beside it to be checked at all (-o pepg takes --learning_rate, --sigma_decay, --top_directions,
# --sigma_alpha, --hidden_sigma).
TRAIN_CONTEXT = {"--learning_rate": ["-o", "pepg"], "--sigma_decay": ["-o", "pepg"], "--top_directions": ["-o", "pepg"],
                 "--sigma_alpha": ["-o", "pepg"], "--hidden_sigma": ["-o", "pepg", "--hidden", "4"],
                 "--train_max_steps_final": ["--train_max_steps", "100"]}


# Nonsense that train.py's check_settings let through when this test was written: a step size of 1e308
# overflows the parameters at the first update, 1e-320 never moves them, a 1e-320 s time limit stops
# before anything is learnt. Kept apart so that their failure names exactly them.
TRAIN_NONSENSE_EXTREMES = {
    "--weight_decay": ["1e308"],
    "--learning_rate": ["1e308", "1e-320"],
    "--time_limit": ["1e-320"],
}


def _train_cases(tmp_path, nonsense):
    cases = Cases(tmp_path, "train")
    for flag, values in nonsense.items():
        for value in values:
            cases.add("train " + flag, lambda d, flag=flag, value=value:
                      [GAME, "-n", "2", "-t", "2", "--log_dir", d / "log"] + TRAIN_CONTEXT.get(flag, [])
                      + [flag + "=" + value], timeout=TRAIN_CASE_TIMEOUT_S)
    return cases


@pytest.mark.parametrize("nonsense", [TRAIN_NONSENSE, TRAIN_NONSENSE_EXTREMES], ids=["numbers", "extremes"])
def test_fuzz_train_nonsense_numbers_are_refused_before_any_run(nonsense, tmp_path):
    cases = _train_cases(tmp_path, nonsense)
    failures = cases.run(tmp_path)
    assert not failures, "%d of %d cases failed:\n%s" % (len(failures), len(cases.cases), "\n".join(failures))


# ---- real processes: what must not block or grow without bound

def _assert_refused(completed, *fragments):
    """conftest's one-line check, and nothing else on stderr either."""
    assert_one_line_usage_error(completed, *fragments)
    assert len(completed.stderr.splitlines()) == 1, completed.stderr


@pytest.mark.parametrize("device", ["fifo", "/dev/zero", "/dev/urandom", "big"])
def test_model_refuses_what_is_not_a_sane_regular_file(device, tmp_path):
    if device == "fifo":
        path = tmp_path / "params.json"
        os.mkfifo(path)
        fragment = "FIFO"
    elif device == "big":
        path = tmp_path / "params.json"
        with open(path, "wb") as stream:
            stream.truncate(65 * 2**20)  # sparse: no disk used
        fragment = "64 MiB"
    else:
        path, fragment = device, "character device"
    _assert_refused(run_script("model.py", GAME, path, timeout=30), fragment, "regular file" if device != "big" else "")


@pytest.mark.slow
@pytest.mark.parametrize("device", ["fifo history", "fifo evaluations", "/dev/zero", "/dev/urandom"])
def test_plot_progress_refuses_what_is_not_a_regular_file(device, tmp_path):
    prefix = tmp_path / "run"
    if device == "fifo history":
        os.mkfifo(str(prefix) + ".hist.json")
        fragment = "FIFO"
    else:
        (tmp_path / "run.hist.json").write_bytes(_dumps(_history(random.Random(3))))
        if device == "fifo evaluations":
            os.mkfifo(str(prefix) + ".log.json")
            fragment = "FIFO"
        else:
            os.symlink(device, str(prefix) + ".log.json")
            fragment = "character device"
    for target in (prefix, str(prefix) + ".hist.json"):
        completed = run_script("plot_progress.py", target, "-o", tmp_path / "out.png", timeout=30)
        _assert_refused(completed, fragment)
    assert not (tmp_path / "out.png").exists()
    assert not [name for name in os.listdir(tmp_path) if name.startswith(".tmp-")]


def test_reader_checks_kind_and_size(tmp_path):
    """cli.read_json_file, the one reader of both commands: a regular file under its limit, nothing else."""
    sys.path.insert(0, ROOT)
    import cli

    path = tmp_path / "p.json"
    path.write_text("[1, 2]")
    assert cli.read_json_file(str(path), "a test file") == [1, 2]
    with pytest.raises(cli.InputFileError, match="over the 3-byte limit"):
        cli.read_json_file(str(path), "a test file", limit=3)
    for name in (os.devnull, "/dev/zero"):
        assert stat.S_ISCHR(os.stat(name).st_mode)
        with pytest.raises(cli.InputFileError, match="character device"):
            cli.read_json_file(name, "a test file")
