#!/usr/bin/env bash
# Train under a real Slurm and check it is the same run as without Slurm.
#
#   cluster/slurm_check.sh [WORKDIR]                     # one node: this machine
#   cluster/slurm_check.sh --hosts CLUSTER [WORKDIR]     # a node on each host of
#                                                        # `cluster/netns_hosts.sh up CLUSTER`
#
# Starts a private Slurm (slurmctld and slurmd as root, no munge: auth/none, ports of its own,
# state and logs in WORKDIR, default a new temporary directory): one node on this machine, or with
# --hosts the controller on h1 and a slurmd on every host, each in that host's namespaces. Then it
# trains the same small run four ways and compares each history and final parameters with the plain
# run's (`python train.py` on this machine), wall-clock columns aside:
#   srun     srun --mpi=pmi2 -n 5 python train.py ARGS    Slurm starts every rank, PMI-2 joins them (pmix, PMIx, for Open MPI)
#   sbatch   sbatch cluster/train.sbatch ARGS             a batch job running that srun
#   alloc    sbatch -n 5 --wrap "python train.py ARGS"    train.py's own mpiexec inside an allocation
#                                                         (Hydra starts its proxies with srun)
# and checks that `srun --mpi=pmi2 -n 1 python train.py` refuses in one line (exit 2) instead of
# hanging. With --hosts every run must have ranks on every host. Slurm is stopped on the way out,
# whatever happens.
#
# Needs root and Debian's slurm-wlm packages: apt-get install slurmctld slurmd slurm-client.
# Exit status: 0 all agree, 1 a check failed, 3 this machine cannot run it (the reason is printed).
set -euo pipefail

repo=$(cd "$(dirname "$0")/.." && pwd)
python=${PYTHON:-$repo/.venv/bin/python}
[ -x "$python" ] || python=$(command -v python3)
args=(cartpole_swingup -o pepg -n 4 -t 2 --generations 3 -e 1 --eval_steps 2 --eval_episodes 2)
run=cartpole_swingup.pepg.1.8
ranks=5
# The srun plugin that gives this python's MPI its PMI: pmi2 for MPICH, pmix for Open MPI (mpi/launch.py).
plugin=$(cd "$repo" && "$python" -c 'import mpi.launch; print(mpi.launch.srun_mpi_plugin())') \
    || cannot "$python cannot load mpi4py"

cannot() { echo "slurm_check: cannot run here: $*" >&2; exit 3; }
fail() { echo "slurm_check: FAILED: $*" >&2; exit 1; }

[ "$(id -u)" = 0 ] || cannot "needs root (slurmd runs jobs as root here)"
for tool in slurmctld slurmd srun sbatch squeue sinfo scontrol; do
    command -v "$tool" >/dev/null || cannot "$tool is missing (apt-get install slurmctld slurmd slurm-client)"
done

cluster=""
if [ "${1:-}" = --hosts ]; then
    [ $# -ge 2 ] || cannot "--hosts needs the directory of a cluster/netns_hosts.sh cluster"
    cluster=$(cd "$2" && pwd)
    shift 2
    [ -s "$cluster/.count" ] || cannot "$cluster holds no cluster: run cluster/netns_hosts.sh up $cluster first"
fi
work=${1:-$(mktemp -d)}
mkdir -p "$work"
work=$(cd "$work" && pwd)
mkdir -p "$work/state" "$work/spool" "$work/logs"

# Nothing of an enclosing Slurm job may leak into this one's commands.
for variable in "${!SLURM_@}"; do unset "$variable"; done
export SLURM_CONF=$work/slurm.conf

# `on I COMMAND...` runs COMMAND on node I; "${head[@]}" COMMAND... on node 1, where the controller
# runs and jobs are submitted.
if [ -n "$cluster" ]; then
    nodes=$(cat "$cluster/.count")
    nodelist="h[1-$nodes]"
    on() { local node=$1; shift; bash "$repo/cluster/netns_hosts.sh" run "$cluster" "h$node" "$@"; }
    head=(bash "$repo/cluster/netns_hosts.sh" run "$cluster" h1)
    controller="h1(169.254.77.1)"
    node_line="NodeName=h[1-$nodes] NodeAddr=169.254.77.[1-$nodes] CPUs=2 State=UNKNOWN"
    node_name() { echo "h$1"; }
else
    nodes=1
    node=$(hostname -s)
    nodelist=$node
    on() { shift; "$@"; }
    head=()
    controller="$node(127.0.0.1)"
    # More CPUs than the machine may have, so five ranks fit on two cores (config_overrides allows it).
    node_line="NodeName=$node NodeAddr=127.0.0.1 CPUs=8 State=UNKNOWN"
    node_name() { echo "$node"; }
fi
read -r ctld_port slurmd_port < <("$python" -c '
import socket
sockets = [socket.socket() for _ in range(2)]
for s in sockets: s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in sockets))')
cat > "$SLURM_CONF" <<EOF
ClusterName=estoolcheck
SlurmctldHost=$controller
SlurmctldPort=$ctld_port
SlurmdPort=$slurmd_port
SlurmUser=root
SlurmdUser=root
AuthType=auth/none
CredType=cred/none
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool/%n
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.%n.pid
SlurmctldLogFile=$work/logs/slurmctld.log
SlurmdLogFile=$work/logs/slurmd.%n.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
SchedulerParameters=sched_min_interval=0
SlurmdParameters=config_overrides
$node_line
PartitionName=check Nodes=ALL Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE
EOF
# Slurm's PMIx (srun --mpi=pmix) makes a directory of the same name on every node: on the namespace hosts, whose
# /tmp is one, it goes where each host has its own (cluster/netns_hosts.sh: node_tmp).
if [ -n "$cluster" ]; then echo "PMIxCliTmpDirBase=$cluster/node_tmp" > "$work/mpi.conf"; fi

pid_files() { ls "$work"/slurmd.*.pid "$work/slurmctld.pid" 2>/dev/null || true; }
stop_slurm() {
    local jobs file pid
    jobs=$(on 1 squeue -h -o %i 2>/dev/null | tr '\n' ' ' || true)
    [ -n "${jobs// /}" ] && on 1 scancel --quiet --full $jobs >/dev/null 2>&1 || true
    for file in $(pid_files); do
        pid=$(cat "$file" 2>/dev/null || true)
        [ -n "$pid" ] && kill "$pid" 2>/dev/null || true
    done
    for file in $(pid_files); do
        pid=$(cat "$file" 2>/dev/null || true)
        for _ in $(seq 1 50); do
            [ -n "$pid" ] && [ -d "/proc/$pid" ] || break
            sleep 0.1
        done
        [ -n "$pid" ] && kill -KILL "$pid" 2>/dev/null || true
    done
}
trap stop_slurm EXIT

on 1 slurmctld -f "$SLURM_CONF" || cannot "slurmctld did not start: $(tail -n 3 "$work/logs/slurmctld.log" 2>/dev/null)"
for i in $(seq 1 "$nodes"); do
    mkdir -p "$work/spool/$(node_name "$i")"
    on "$i" slurmd -f "$SLURM_CONF" -N "$(node_name "$i")" \
        || cannot "slurmd did not start on $(node_name "$i"): $(tail -n 3 "$work/logs/slurmd.$(node_name "$i").log" 2>/dev/null)"
done
states() { on 1 sinfo -h -N -o %t 2>/dev/null | sort -u | tr '\n' ' '; }
for _ in $(seq 1 100); do
    [ "$(states)" = "idle " ] && break
    sleep 0.2
done
[ "$(states)" = "idle " ] || cannot "the nodes never became idle ($(states)): $(tail -n 3 "$work"/logs/slurmd.*.log)"
echo "slurm: $nodes node(s) $nodelist idle (slurmctld port $ctld_port, slurmd port $slurmd_port, state in $work)"

cd "$repo"
# sbatch passes this environment to its jobs: the venv's python first on PATH.
export PATH=$(dirname "$python"):$PATH

# Slurm's pmi2 plugin takes each PMI-1 request from a single read of at most 1024 bytes; a longer line
# is parsed as two requests and the ranks abort in MPI_Init, or wait there for ever. train.py keeps its
# lines short (mpi/rank.py's start_mpi); should one outgrow the read again, stop at its first sign and say so.
misread_by_slurm() { grep -q "mpi/pmi2: value not properly terminated\|mpi/pmi2: request not begin with" "$1"; }
misread="Slurm's pmi2 plugin misread a PMI request longer than its 1024-byte read (see start_mpi in mpi/rank.py)"

wait_for_job() {  # JOBID [OUTPUT]: until it has left the queue (sbatch --wait polls only every few seconds);
                  # status 10, the job cancelled, as soon as OUTPUT shows Slurm misreading a request
    for _ in $(seq 1 600); do
        [ -z "$(on 1 squeue -h -j "$1" -o %i 2>/dev/null)" ] && return 0
        if [ -n "${2:-}" ] && [ -f "$2" ] && misread_by_slurm "$2"; then
            on 1 scancel --quiet "$1" || true
            wait_for_job "$1"
            return 10
        fi
        sleep 0.2
    done
    fail "job $1 still queued or running after 120 s"
}

until_misread() {  # OUTPUT COMMAND...: COMMAND's status, its output in OUTPUT; 10, COMMAND stopped, as soon
                   # as OUTPUT shows Slurm misreading a request
    local output=$1 pid status=0
    shift
    "$@" > "$output" 2>&1 &
    pid=$!
    while kill -0 "$pid" 2>/dev/null; do
        if misread_by_slurm "$output"; then
            kill "$pid" 2>/dev/null || true
            wait "$pid" || true
            return 10
        fi
        sleep 0.2
    done
    wait "$pid" || status=$?
    return "$status"
}

echo "plain: python train.py ${args[*]}"
"$python" train.py "${args[@]}" --log_dir "$work/plain" > "$work/plain.out" 2>&1 || fail "plain run: $(tail -3 "$work/plain.out")"

link_bytes() { if [ -n "$cluster" ]; then bash "$repo/cluster/netns_hosts.sh" bytes "$cluster"; fi; }
echo "srun: srun --mpi=$plugin -N $nodes -n $ranks python train.py ..."
link_bytes > "$work/links.before"
status=0
# PMI_DEBUG=1: MPICH prints every PMI request it sends, so the longest can be measured.
until_misread "$work/srun.out" timeout 120 "${head[@]}" srun --mpi=$plugin --kill-on-bad-exit=1 -N "$nodes" -n "$ranks" \
    --export=ALL,PMI_DEBUG=1 python train.py "${args[@]}" --log_dir "$work/srun" || status=$?
[ "$status" = 10 ] && fail "srun run: $misread"
grep -q "can not load PMIx library" "$work/srun.out" \
    && cannot "Slurm's PMIx plugin (srun --mpi=pmix) cannot load libpmix.so: apt-get install libpmix-dev"
[ "$status" = 0 ] || fail "srun run, exit $status: $(tail -n 5 "$work/srun.out")"
longest=$(sed -n 's/^.*send to fd=[0-9]* pmi: \(cmd=.*\)$/\1/p' "$work/srun.out" | awk '{ n = length($0) + 1; if (n > m) m = n } END { print m + 0 }')
[ "$plugin" = pmi2 ] && echo "srun: the longest PMI request was $longest bytes (Slurm's pmi2 plugin reads 1024 at a time)"
[ "$longest" -lt 1024 ] || fail "srun run: a PMI request of $longest bytes, longer than Slurm's read: $misread"
if [ -n "$cluster" ]; then
    link_bytes | paste -d ' ' - "$work/links.before" |
        awk '{ printf "srun: %s-%s link carried %d bytes\n", $1, $2, $3 + $4 - $7 - $8 }'
fi

echo "sbatch: sbatch -N $nodes --ntasks=$ranks cluster/train.sbatch ..."
job=$(on 1 sbatch --parsable -N "$nodes" --ntasks="$ranks" -o "$work/sbatch.out" cluster/train.sbatch "${args[@]}" \
      --log_dir "$work/sbatch")
status=0
wait_for_job "$job" "$work/sbatch.out" || status=$?
[ "$status" = 10 ] && fail "sbatch run: $misread"

echo "alloc: sbatch -N $nodes -n $ranks --wrap \"python train.py ...\""
job=$(on 1 sbatch --parsable -N "$nodes" -n "$ranks" -o "$work/alloc.out" --wrap "python train.py ${args[*]} --log_dir $work/alloc")
wait_for_job "$job"

echo "lone task: srun --mpi=$plugin -n 1 python train.py ... (must refuse)"
status=0
timeout 60 "${head[@]}" srun --mpi=$plugin -n 1 python train.py "${args[@]}" --log_dir "$work/lone" > "$work/lone.out" 2>&1 || status=$?
[ "$status" = 2 ] && [ "$(grep -c '^error: ' "$work/lone.out")" = 1 ] \
    || fail "srun -n 1: exit $status, expected 2 and one error line: $(cat "$work/lone.out")"
grep '^error: ' "$work/lone.out"

"$python" - "$work" "$run" "$([ -n "$cluster" ] && echo "$nodes" || echo 0)" <<'EOF' || exit 1
import os
import sys

sys.path.insert(0, os.path.join(os.getcwd(), "tests"))
from conftest import comparable, load

work, run, hosts = sys.argv[1], sys.argv[2], int(sys.argv[3])  # hosts: with --hosts, h1..hN must all hold ranks
plain = load(os.path.join(work, "plain"), run, ".hist.json")
plain_params = load(os.path.join(work, "plain"), run, ".json")["params"]
failed = False
for name in ("srun", "sbatch", "alloc"):
    output = open(os.path.join(work, name + ".out")).read()
    layout = [line for line in output.splitlines() if line.startswith("ranks per host:")]
    try:
        history = load(os.path.join(work, name), run, ".hist.json")
        params = load(os.path.join(work, name), run, ".json")["params"]
    except OSError as error:
        print("%s: no history (%s); its output:\n%s" % (name, error, output[-2000:]))
        failed = True
        continue
    same = comparable(history) == comparable(plain) and params == plain_params
    print("%s: %s; %d generations, %s" % (name, layout[0] if layout else "no ranks-per-host line",
                                         len(history["rows"]), "same history and parameters as plain" if same
                                         else "DIFFERENT from plain"))
    everywhere = all(" h%d " % i in layout[0].replace(",", " ") + " " for i in range(1, hosts + 1)) if layout else False
    if hosts and not everywhere:
        print("%s: ranks are not on every one of h1..h%d" % (name, hosts))
    failed = failed or not same or not layout or (hosts and not everywhere)
sys.exit(1 if failed else 0)
EOF
echo "slurm_check: all agree"
