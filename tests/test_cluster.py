"""train.py across hosts: three "hosts" on this machine (cluster/netns_hosts.sh), each a network namespace
with its own sshd, hostname, IPC namespace, /dev/shm and boot id, joined by veth links; every launch mode
puts ranks on all three, MPI bytes cross the links, and the run is the single-host run, row for row.

Needs root, `ip netns`, unshare/nsenter and openssh-server; skipped, with the reason, without them.
"""

import os
import subprocess
import pytest

import mpi.launch
import mpi.rank
from conftest import (MPI_FAMILIES, NETNS_HOSTS, ROOT, MpiVenv, assert_one_line_usage_error, comparable, load,
                      missing_for_a_cluster, mpi_venv, namespace_cluster, run_train, script_command)

ARGS = ["cartpole_swingup", "-o", "pepg", "-n", "4", "-t", "2", "--generations", "3", "-e", "1",
        "--eval_steps", "2", "--eval_episodes", "2"]
RUN = "cartpole_swingup.pepg.1.8"
LAYOUT = "h1:2\nh2:2\nh3:1\n"  # 5 ranks: the master and a worker on h1, two workers on h2, one on h3
RANKS_PER_HOST = "ranks per host: h1 2, h2 2, h3 1"


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Hosts h1..h3 for the module's tests."""
    with namespace_cluster(str(tmp_path_factory.mktemp("cluster")),
                           {"hosts": LAYOUT, "hosts_open_mpi": MpiVenv("Open MPI", "").hostfile(LAYOUT),
                            "hosts_h2_first": "h2:2\nh3:2\nh1:1\n",
                            "hosts_h2_first_open_mpi": MpiVenv("Open MPI", "").hostfile("h2:2\nh3:2\nh1:1\n")}) as directory:
        yield directory


def link_bytes(cluster):
    """{(host, host): bytes both ways} for every link of the cluster."""
    listed = subprocess.run(["bash", NETNS_HOSTS, "bytes", cluster], capture_output=True, text=True, check=True)
    counts = {}
    for line in listed.stdout.splitlines():
        first, second, one_way, other_way = line.split()
        counts[(first, second)] = int(one_way) + int(other_way)
    return counts


def run_on_h1(cluster, command, extra_env=None, timeout=120):
    """`command` on h1, output captured; `extra_env` should say how the MPI reaches the others over the cluster's
    ssh (MpiVenv.cluster_environment)."""
    env = dict(os.environ, **(extra_env or {}))
    return subprocess.run(["bash", NETNS_HOSTS, "run", cluster, "h1"] + command, cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def single_host_run(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("single_host")
    run_train(ARGS, log_dir)
    return log_dir


LAUNCH_MODES = {"MPICH": ["--hostfile", "HYDRA_HOST_FILE", "mpirun -np 1", "mpirun -np 5"],
                "Open MPI": ["--hostfile", "mpirun -np 1", "mpirun -np 5"]}


def blas_settings(mpi):
    """What a user passes Open MPI's mpirun so that ranks on other hosts get the BLAS settings of this one (-x for
    each; Hydra passes the whole environment): without them they may pick other kernels, and round otherwise."""
    names = sorted(name for name in os.environ if name.startswith(("OPENBLAS_", "OMP_", "MKL_")))
    return [word for name in names for word in ("-x", name)] if mpi.open_mpi else []


def launch(mode, mpi, cluster, log_dir):
    """The command and environment of one launch mode under `mpi` (an MpiVenv), all on the cluster's hosts."""
    hosts = os.path.join(cluster, "hosts" if not mpi.open_mpi else "hosts_open_mpi")
    train = mpi.train(*ARGS) + ["--log_dir", str(log_dir)]
    reach = mpi.cluster_environment(cluster)
    hostfile_option = "--hostfile" if mpi.open_mpi else "-f"
    return {
        "--hostfile": (train + ["--hostfile", hosts], reach),
        "HYDRA_HOST_FILE": (train, dict(reach, HYDRA_HOST_FILE=hosts)),
        "mpirun -np 1": (mpi.mpirun(*mpi.cluster_options(cluster), hostfile_option, hosts, "-np", "1") + train, reach),
        "mpirun -np 5": (mpi.mpirun(hostfile_option, hosts, *blas_settings(mpi), "-np", "5") + train, reach),
    }[mode]


@pytest.mark.slow
@pytest.mark.parametrize("family, mode", [(family, mode) for family in MPI_FAMILIES for mode in LAUNCH_MODES[family]])
def test_every_launch_mode_runs_on_every_host(cluster, single_host_run, tmp_path, family, mode):
    """Under either MPI: ranks on every host, MPI's bytes across the links, and the one-host run's history (which
    is MPICH's: the same run under Open MPI across hosts is the same run, bit for bit)."""
    mpi = mpi_venv(family)
    command, extra_env = launch(mode, mpi, cluster, tmp_path)
    before = link_bytes(cluster)
    completed = run_on_h1(cluster, command, extra_env)
    after = link_bytes(cluster)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    assert RANKS_PER_HOST in completed.stdout.splitlines(), completed.stdout
    assert "MPI: %s " % family in completed.stdout, completed.stdout
    # Every host's ranks have the launcher's environment: the same BLAS settings, hence the same rounding as rank 0,
    # so no replica needs resynchronising. Open MPI's mpiexec passes it to other hosts only when told to: train.py's
    # own launch tells it, and the user's `mpirun -np 5` is given -x (blas_settings).
    assert "resynchronised" not in completed.stdout, completed.stdout
    crossed = {link: after[link] - before[link] for link in after}
    print("%s, %s: bytes across the links %s" % (family, mode, crossed))
    assert crossed[("h1", "h2")] > 4096 and crossed[("h1", "h3")] > 4096, crossed
    if not mpi.open_mpi:
        # Hydra talks only between h1 and each other host; all that passes between h2 and h3 is MPI's
        # (h2's workers and h3's), which a transport that took them for one machine would keep in memory.
        # Open MPI's TCP transport joins two ranks only once they talk, and workers never talk to each other.
        assert crossed[("h2", "h3")] > 4096, crossed
    history = load(tmp_path, RUN, ".hist.json")
    assert len(history["rows"]) == 3
    assert comparable(history) == comparable(load(single_host_run, RUN, ".hist.json"))
    assert load(tmp_path, RUN, ".json")["params"] == load(single_host_run, RUN, ".json")["params"]


@pytest.mark.slow
@pytest.mark.parametrize("family", MPI_FAMILIES)
def test_a_lone_rank_far_from_its_mpirun_says_what_to_run(cluster, tmp_path, family):
    """`mpirun HOSTS -np 1` whose rank lands on another host than mpirun's cannot see the hosts."""
    mpi = mpi_venv(family)
    train = mpi.train(*ARGS) + ["--log_dir", str(tmp_path)]
    hosts = os.path.join(cluster, "hosts_h2_first")
    placed = mpi.mpirun("--hostfile", hosts + "_open_mpi", "-np", "1") if mpi.open_mpi else mpi.mpirun(
        "-f", hosts, "-np", "1")
    completed = run_on_h1(cluster, placed + train, mpi.cluster_environment(cluster))
    assert_one_line_usage_error(completed, "mpirun on h1", "from h2", "--hostfile HOSTS", "-np N+1")


def test_a_missing_hostfile_is_a_one_line_error(tmp_path):
    completed = run_train(ARGS + ["--hostfile", str(tmp_path / "nowhere")], tmp_path, expect_status=None)
    assert_one_line_usage_error(completed, "cannot read hostfile", "nowhere")


def test_a_hostfile_naming_no_host_is_a_one_line_error(tmp_path):
    (tmp_path / "hosts").write_text("# no host yet\n\n")
    completed = run_train(ARGS + ["--hostfile", str(tmp_path / "hosts")], tmp_path, expect_status=None)
    assert_one_line_usage_error(completed, "names no host")


def test_hydra_host_file_that_cannot_be_read_is_a_one_line_error(tmp_path):
    completed = subprocess.run(script_command("train.py", *ARGS) + ["--log_dir", str(tmp_path)], cwd=ROOT,
                               env=dict(os.environ, HYDRA_HOST_FILE=str(tmp_path / "gone")), capture_output=True,
                               text=True, timeout=60)
    assert_one_line_usage_error(completed, "cannot read hostfile", "gone")


def test_an_outer_mpiexecs_placement_is_read_from_its_command_line(tmp_path):
    """What `mpirun ... -np 1 python train.py` passes on to the relaunch: hosts, launcher, paths made absolute."""
    (tmp_path / "hosts").write_text("a:2\nb\n")
    arguments = ["-genv", "X", "1", "-np", "1", "-f", "hosts", "-launcher", "ssh", "-launcher-exec", "bin/ssh",
                 "-ppn", "2", "python", os.path.join(ROOT, "train.py"), "cartpole_swingup", "-f", "ignored"]
    assert mpi.launch._placement_options(arguments, str(tmp_path)) == [
        "-f", str(tmp_path / "hosts"), "-launcher", "ssh", "-launcher-exec", str(tmp_path / "bin/ssh"), "-ppn", "2"]
    assert mpi.launch._placement_options(["-n", "1", "--host", "a,b", "python", "train.py"], str(tmp_path)) == [
        "-hosts", "a,b"]
    assert mpi.launch._placement_options(["-np", "1", "python", "train.py"], str(tmp_path)) == []
    with pytest.raises(mpi.launch.LaunchError, match="cannot read hostfile"):
        mpi.launch._placement_options(["-f", "missing", "python", "train.py"], str(tmp_path))


@pytest.mark.parametrize("text, fragment", [("", "names no host"), ("h1:0\n", "is not `host` or `host:slots`"),
                                            ("root:x:0:0\n", "line 1"), ("\xff", "not text")])
def test_hostfiles_mpiexec_would_choke_on_are_refused(tmp_path, text, fragment):
    (tmp_path / "hosts").write_bytes(text.encode("latin-1"))
    with pytest.raises(mpi.launch.LaunchError, match=fragment.replace("`", ".")):
        mpi.launch.read_hostfile(str(tmp_path / "hosts"))
    with pytest.raises(mpi.launch.LaunchError, match="not a regular file"):
        mpi.launch.read_hostfile(str(tmp_path))


def run_slurm_check(mpi, *arguments):
    """cluster/slurm_check.sh's output under `mpi` (an MpiVenv); the test skips, with the script's reason, where
    Slurm cannot run."""
    completed = subprocess.run(["bash", os.path.join(ROOT, "cluster", "slurm_check.sh")] + [str(a) for a in arguments],
                               cwd=ROOT, capture_output=True, text=True, timeout=200,
                               env=dict(os.environ, PYTHON=mpi.python))
    if completed.returncode == 3:
        pytest.skip(completed.stderr.strip().splitlines()[-1])
    print(completed.stdout)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    return completed.stdout


def slurm_layouts(output):
    """{mode: its `ranks per host` line} from slurm_check.sh's verdicts, for the runs that matched the plain one."""
    layouts = {}
    for line in output.splitlines():
        mode, _, rest = line.partition(": ")
        if mode in ("srun", "sbatch", "alloc") and rest.endswith("same history and parameters as plain"):
            layouts[mode] = rest.split(";")[0]
    return layouts


@pytest.mark.slow
def test_slurm_on_one_machine_trains_the_same_run(tmp_path):
    """A private one-node Slurm: srun --mpi=pmi2, an sbatch script and train.py's own mpiexec inside an allocation
    all give the plain run's history, and a lone srun task refuses in one line. Where the namespace hosts can be
    built, the test below runs all this on three hosts, under both MPIs, and this one is not needed."""
    if missing_for_a_cluster() is None:
        pytest.skip("the namespace hosts can be built here: test_slurm_across_the_hosts_trains_the_same_run runs "
                    "these Slurm modes on them")
    mpi = mpi_venv("MPICH")
    output = run_slurm_check(mpi, tmp_path / "slurm")
    assert set(slurm_layouts(output)) == {"srun", "sbatch", "alloc"}, output
    assert "error: this is the only task of a Slurm job step" in output
    assert "srun --mpi=%s" % ("pmix" if mpi.open_mpi else "pmi2") in output, output


@pytest.mark.slow
@pytest.mark.parametrize("family", MPI_FAMILIES)
def test_slurm_across_the_hosts_trains_the_same_run(cluster, tmp_path, family):
    """The same with a slurmd on each namespace host and the controller on h1: every mode puts ranks on all three
    hosts, and (MPICH) MPI's bytes cross the h2-h3 link (where neither Slurm's nor Hydra's control traffic goes)."""
    mpi = mpi_venv(family)
    output = run_slurm_check(mpi, "--hosts", cluster, tmp_path / "slurm")
    assert slurm_layouts(output) == {mode: RANKS_PER_HOST for mode in ("srun", "sbatch", "alloc")}, output
    assert "srun --mpi=%s" % ("pmix" if mpi.open_mpi else "pmi2") in output, output
    assert "error: this is the only task of a Slurm job step" in output
    if not mpi.open_mpi:
        # Under Slurm MPICH runs over libfabric (mpi.rank.start_mpi), whose start-up moves about 4 kB between two
        # workers' hosts, against UCX's 34 kB; an srun job that does not start MPI moves nothing across that link.
        # (Open MPI's TCP transport joins two ranks only once they talk, and workers never talk to each other.)
        crossed = int(output.split("srun: h2-h3 link carried ")[1].split()[0])
        assert crossed > 1024, output
