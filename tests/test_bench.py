"""The bench/ scripts at toy sizes: they must keep running as the code they measure changes.

Their figures are checked only where a figure does not depend on the machine's speed (the
bytes a worker receives); timings are only checked for being there.
"""

import json
import os
import re
import subprocess
import sys

import pytest

import es
from conftest import ROOT, mpi_venv


def run_bench(script, *args, timeout=180):
    completed = subprocess.run([sys.executable, os.path.join(ROOT, "bench", script), *args], cwd=ROOT,
                               capture_output=True, text=True, timeout=timeout)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    return completed.stdout


def table_rows(output, first_column_pattern):
    return [line.split() for line in output.splitlines() if re.match(first_column_pattern, line)]


@pytest.mark.slow
def test_traffic_per_generation_does_not_grow_with_the_network():
    for observation_size in (0, 28):
        rows = table_rows(run_bench("traffic.py", "--sizes", "10", "1000", "--generations", "2",
                                    "--observation_size", str(observation_size)), r"(%s)\s" % "|".join(es.OPTIMIZER_NAMES))
        by_optimizer = {}
        for optimizer, params, start_bytes, per_generation, _, sent in rows:
            by_optimizer.setdefault(optimizer, {})[int(params)] = (float(start_bytes), float(per_generation), float(sent))
        assert sorted(by_optimizer) == sorted(es.OPTIMIZER_NAMES)
        for optimizer, sizes in by_optimizer.items():
            assert sizes[10][1] == sizes[1000][1] > 0, optimizer    # per generation: the same bytes
            assert sizes[10][2] == sizes[1000][2] > 0, optimizer    # and the same bytes sent back
            assert sizes[1000][0] > sizes[10][0], optimizer          # only the one-off start message grows


@pytest.mark.slow
def test_scaling_prints_both_layouts():
    rows = table_rows(run_bench("scaling.py", "--games", "cartpole_swingup", "--generations", "2",
                                "--population", "4"), r"cartpole_swingup\s")
    assert [row[1] for row in rows] == ["1", "2"]
    assert all(float(row[2]) > 0 for row in rows)


def test_rollout_overhead_ratio_is_printed():
    output = run_bench("rollout.py", "--episodes", "1", "--episode_len", "30", "--repeats", "1")
    ratio = float(re.search(r"ratio simulate / raw env.step \(same actions\): ([0-9.]+)", output).group(1))
    assert 0.5 < ratio < 5
    normalised = run_bench("rollout.py", "--episodes", "2", "--episode_len", "30", "--repeats", "1", "--obs_norm")
    assert 0.2 < float(re.search(r"ratio normalised / plain simulate: ([0-9.]+)", normalised).group(1)) < 5


def test_rastrigin_ranks_all_four_optimizers():
    output = run_bench("rastrigin.py", "--generations", "10", "--seeds", "0", "--overhead-generations", "1",
                       "--sizes", "100")
    ranking = re.search(r"ranking by median at generation 10: (.*)", output).group(1)
    assert sorted(re.findall(r"(CMA-ES|PEPG|OpenAI-ES|GA) \(", ranking)) == ["CMA-ES", "GA", "OpenAI-ES", "PEPG"]


@pytest.mark.slow
def test_solve_rate_reports_every_seed():
    output = run_bench("solve_rate.py", "--seeds", "0", "1", "--", "cartpole_swingup", "-n", "1", "-t", "4",
                       "--generations", "2", "--eval_steps", "1", "--eval_episodes", "2")
    assert [row[0] for row in table_rows(output, r"\s+\d+\s+-?[0-9.]+\s")] == ["0", "1"]


@pytest.mark.slow
def test_learning_reports_every_seed_and_draws_its_curve(tmp_path):
    png = tmp_path / "curve.png"
    output = run_bench("learning.py", "bullet_hopper", "--steps", "600", "--seeds", "0", "1", "--episodes", "2",
                       "--out", str(tmp_path), "--png", str(png), "--", "-n", "1", "-t", "4", "--eval_steps", "2",
                       "--eval_episodes", "2")
    rows = table_rows(output, r"\s+\d+\s+-?[0-9.]+\s")
    assert [row[0] for row in rows] == ["0", "1"]
    assert all(int(row[3]) >= 600 for row in rows)  # the budget was spent, in training steps
    assert png.stat().st_size > 10_000 and "learning curves: %s" % png in output
    # --resume takes seed 0's run on to a larger budget from its checkpoint: the rows it had stay, more follow.
    history = next((tmp_path / "bullet_hopper.seed0").glob("*.hist.json"))
    rows_before = json.loads(history.read_text())["rows"]
    output = run_bench("learning.py", "bullet_hopper", "--steps", "1200", "--seeds", "0", "--episodes", "2",
                       "--out", str(tmp_path), "--png", str(png), "--resume", "--", "-n", "1", "-t", "4",
                       "--eval_steps", "2", "--eval_episodes", "2")
    rows_after = json.loads(history.read_text())["rows"]
    assert int(table_rows(output, r"\s+\d+\s+-?[0-9.]+\s")[0][3]) >= 1200
    assert len(rows_after) > len(rows_before) and rows_after[:len(rows_before)] == rows_before


@pytest.mark.slow
def test_master_prints_rank_zeros_cpu_and_the_long_run_ratio():
    output = run_bench("master.py", "--quick", timeout=120)
    cpu_rows = table_rows(output, r"\s+\d+\s+\d+\s+[0-9.]+\s")
    assert [(row[0], row[1]) for row in cpu_rows] == [("2", "8"), ("3", "12")]
    assert all(len(row) == 7 and all(float(value) > 0 for value in row) for row in cpu_rows)
    length_rows = {row[0]: row for row in table_rows(output, r"\s+(early|end|ratio)\s")}
    assert sorted(length_rows) == ["early", "end", "ratio"]
    assert all(len(row) == 5 and all(float(value) > 0 for value in row[2:]) for row in length_rows.values())
    assert output.count("command: python ") == 3


@pytest.mark.slow
def test_master_can_give_rank_zero_a_core_of_its_own():
    output = run_bench("master.py", "--quick", "--own_core", timeout=120)
    if len(os.sched_getaffinity(0)) < 2:
        assert "one CPU only" in output
    else:
        assert "rank 0 on CPU %d, the workers on CPU " % min(os.sched_getaffinity(0)) in output
    assert len(table_rows(output, r"\s+\d+\s+\d+\s+[0-9.]+\s")) == 2


@pytest.mark.slow
def test_master_phases_names_where_rank_zeros_cpu_goes():
    output = run_bench("master_phases.py", "--workers", "2", "--generations", "4", "--own_core", timeout=120)
    pinned = "rank 0 on CPU %d, the workers on CPU " % min(os.sched_getaffinity(0))
    assert (pinned if len(os.sched_getaffinity(0)) > 1 else "one CPU only") in output.splitlines()[0]
    assert "over 4 generations" in output
    phases = {line[:28].strip(): line[28:].split() for line in output.splitlines()[3:]}
    assert {"ask", "conclude (tell)", "finish (results)", "poll", "finish_generation (files)"} <= set(phases)
    assert all(float(ms) >= 0 and float(calls) > 0 for ms, calls in phases.values())
    assert float(phases["conclude (tell)"][1]) == 1.0  # one update a generation


@pytest.mark.slow
def test_mpis_measures_both_mpis_and_their_ratio():
    """bench/mpis.py at toy sizes: each measure under each MPI, then the ratio (needs the Open MPI venv)."""
    open_mpi = mpi_venv("Open MPI")
    output = run_bench("mpis.py", "--quick", "--pythons", mpi_venv("MPICH").python, open_mpi.python, timeout=240)
    rows = re.findall(r"^(master cpu ms/gen, 2 workers|2-worker speed-up, \S+)\s+(MPICH \S+|Open MPI \S+|ratio 2nd / 1st)"
                      r"\s+([0-9.]+)\s+[0-9.]+-[0-9.]+$", output, re.M)
    assert [(measure.split(",")[0], mpi.split()[0]) for measure, mpi, _ in rows] == [
        (measure, mpi) for measure in ("master cpu ms/gen", "2-worker speed-up") for mpi in ("MPICH", "Open", "ratio")
    ], output
    assert all(float(figure) > 0 for _, _, figure in rows), output


def test_hidden_stall_shows_each_layers_share_of_the_step():
    output = run_bench("hidden_stall.py", "cartpole_swingup", "--hidden", "4", "--init_gain", "1", "--pairs", "2",
                       "--draws", "2", "--estimates", "2", "--match_linear_step", timeout=60)
    assert "pepg's step from 2 independent populations" in output, output
    # 4 tanh features of 5 observations are shorter than the observations: the multiplier is above 1.
    shorter = re.search(r"on unit-variance observations: ([0-9.]+) times shorter than the observations "
                        r"\(--match_linear_step's multiplier\), used below", output)
    assert shorter and float(shorter.group(1)) > 1.2, output
    shares = [float(share) for share in re.findall(r"share of the step's squared length ([0-9.]+)", output)]
    assert len(shares) == 2 and abs(sum(shares) - 1) < 0.01, output


PPO_PYTHON = os.environ.get("TRAIN_TEST_PPO_PYTHON") or os.path.join(ROOT, ".venv-ppo", "bin", "python")


def test_vs_ppo_without_its_venv_says_how_to_make_it(tmp_path):
    completed = subprocess.run([sys.executable, os.path.join(ROOT, "bench", "vs_ppo.py"), "bullet_hopper",
                                "--seconds", "5", "--ppo_python", str(tmp_path / "none" / "python")],
                               cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert completed.returncode == 2 and "Traceback" not in completed.stderr, completed.stderr
    assert "pip install -r bench/requirements-ppo.txt" in completed.stderr, completed.stderr


@pytest.mark.slow
def test_vs_ppo_trains_both_on_one_clock_and_draws_them(tmp_path):
    """bench/vs_ppo.py at toy size: ES over a real MPI rank and SB3's PPO (needs the PPO venv)."""
    if not os.access(PPO_PYTHON, os.X_OK):
        pytest.skip("no PPO venv at %s: python3 -m venv .venv-ppo && .venv-ppo/bin/pip install -r "
                    "bench/requirements-ppo.txt" % PPO_PYTHON)
    png = tmp_path / "vs.png"
    output = run_bench("vs_ppo.py", "bullet_hopper", "--seconds", "6", "--episodes", "2", "--ppo_eval_every", "2",
                       "--ppo_python", PPO_PYTHON, "--out", str(tmp_path), "--png", str(png), "--", "-n", "1",
                       "-t", "4", "--eval_steps", "2", timeout=300)
    rows = {row[0]: row for row in table_rows(output, r"(ES|PPO) \(")}
    assert set(rows) == {"ES", "PPO"}, output
    for row in rows.values():  # ... train steps, seconds, final, (std X)
        assert int(row[-5]) > 0 and float(row[-4]) >= 6, output  # the budget was spent, on each system's own clock
    assert re.search(r"first evaluation >= 2000: ES .*, PPO .*", output), output
    assert png.stat().st_size > 10_000 and "score against seconds: %s" % png in output
