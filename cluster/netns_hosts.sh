#!/usr/bin/env bash
# A cluster of N "hosts" on one Linux machine, for trying train.py across hosts without hardware.
#
#   cluster/netns_hosts.sh up DIR [N]      # build hosts h1..hN (default 3); DIR must be empty or new
#   cluster/netns_hosts.sh run DIR HOST COMMAND...   # run COMMAND on HOST (in the current directory)
#   cluster/netns_hosts.sh bytes DIR       # bytes each link carried: "hI hJ I_TO_J J_TO_I", a line a link
#   cluster/netns_hosts.sh cut DIR HOST [PEER]   # a partition: HOST's links (or only its link to PEER) down
#   cluster/netns_hosts.sh mend DIR HOST [PEER]  # those links up again
#   cluster/netns_hosts.sh pids DIR        # what runs on each host: "hI PID COMMAND", a line a process
#   cluster/netns_hosts.sh down DIR        # end every process on the hosts and remove them
#
# Each host is a network namespace joined to every other by a veth pair of its own (a full mesh,
# so a link's byte counters are the traffic of that one pair of hosts and nothing else), with the
# link-local address 169.254.77.I, and an sshd that runs in private UTS, IPC and mount
# namespaces: its own hostname hI, its own /dev/shm, its own /etc/hosts naming the others, and its
# own /proc/sys/kernel/random/boot_id. The IPC namespace, /dev/shm and boot id matter: UCX, the
# mpich wheel's transport, takes processes that can reach each other's shared memory (and share a
# boot id) for one machine and joins their ranks through it, so with only a hostname and a network
# of their own no MPI byte crosses the links. Everything started over ssh (Hydra's proxies, the
# ranks) lives in its host's namespaces. The machine's own network is not touched.
#
# `up` writes into DIR:
#   hosts        a Hydra hostfile (h1..hN, one slot each; edit to taste)
#   ssh          the ssh for Hydra: `-launcher ssh -launcher-exec DIR/ssh`, or HYDRA_LAUNCHER=ssh and
#                HYDRA_LAUNCHER_EXEC=DIR/ssh in the environment
#   env          those two variables as shell exports, to `source`
# Needs root, iproute2 (`ip netns`), util-linux (unshare, nsenter) and openssh-server/-client.
set -euo pipefail

SUBNET=169.254.77
usage() { sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2; }
die() { echo "netns_hosts.sh: $*" >&2; exit 1; }

[ $# -ge 2 ] || usage
action=$1
dir=$2
shift 2
case "$dir" in /*) ;; *) dir="$PWD/$dir" ;; esac

# Namespace names carry a tag of DIR, so clusters in two directories never meet.
tag=esh$(printf '%s' "$dir" | md5sum | cut -c1-6)
host_ns() { echo "$tag-h$1"; }
host_count() { cat "$dir/.count" 2>/dev/null || echo 0; }
host_pid() { cat "$dir/h$1/sshd.pid" 2>/dev/null || true; }

# In a host's namespaces, from `up`: set it apart, then become its sshd.
if [ "$action" = _host ]; then
    i=$1
    hostname "h$i"
    mount -t tmpfs -o size=512m,mode=1777 tmpfs /dev/shm
    # A directory whose path every host shares and whose contents are its own, as a node's /tmp is on a cluster
    # (/tmp itself stays shared: it stands for the cluster's shared file system). Slurm's PMIx keeps its
    # per-node files there (cluster/slurm_check.sh: PMIxCliTmpDirBase), which would collide in one /tmp.
    mount -t tmpfs -o size=64m,mode=1777 tmpfs "$dir/node_tmp"
    mount --bind "$dir/h$i/boot_id" /proc/sys/kernel/random/boot_id
    mount --bind "$dir/etc_hosts" /etc/hosts
    # `ip netns exec` gave this host a /sys of its own, without the machine's cgroup mounts; slurmd
    # wants them (cluster/slurm_check.sh --hosts), so mount the same hierarchies again, as pid 1 sees them.
    awk '{ for (i = 7; i <= NF; i++) if ($i == "-") { print $5, $(i + 1), $(i + 3); break } }' /proc/1/mountinfo |
        while read -r point type options; do
            case "$point" in /sys/fs/cgroup|/sys/fs/cgroup/*) ;; *) continue ;; esac
            case "$type" in
                tmpfs) mount -t tmpfs -o mode=755 tmpfs "$point" ;;
                cgroup) mkdir -p "$point" && mount -t cgroup -o "$options" cgroup "$point" ;;
                cgroup2) mkdir -p "$point" && mount -t cgroup2 cgroup2 "$point" ;;
            esac || true
        done
    exec /usr/sbin/sshd -D -e -f "$dir/sshd_config" -o "ListenAddress=$SUBNET.$i" \
        -o "PidFile=$dir/h$i/sshd.daemon.pid"
fi

down() {
    local ns pids
    # Every namespace of this DIR's cluster, even one that a failed `up` left without its count.
    for ns in $(ip netns list 2>/dev/null | awk -v prefix="$tag-h" 'index($1, prefix) == 1 { print $1 }'); do
        # Every process on the host: its sshd, the sessions it started, their ranks.
        for signal in TERM KILL; do
            pids=$(ip netns pids "$ns" 2>/dev/null || true)
            [ -n "$pids" ] || break
            kill -s "$signal" $pids 2>/dev/null || true
            for _ in $(seq 1 20); do
                [ -z "$(ip netns pids "$ns" 2>/dev/null || true)" ] && break
                sleep 0.1
            done
        done
        ip netns delete "$ns" 2>/dev/null || true
    done
    rm -f "$dir/.count"
}

up() {
    local count=${1:-3} i ns
    [ "$(id -u)" = 0 ] || die "needs root (network namespaces, mounts)"
    for tool in ip unshare nsenter ssh ssh-keygen /usr/sbin/sshd; do
        command -v "$tool" >/dev/null || die "$tool is missing (apt-get install iproute2 util-linux openssh-server openssh-client)"
    done
    [ "$count" -ge 1 ] && [ "$count" -le 200 ] || die "N must be 1 to 200"
    mkdir -p "$dir"
    [ -e "$dir/.count" ] && die "$dir already holds a cluster: run \`$0 down $dir\` first"
    echo "$count" > "$dir/.count"
    trap 'down' EXIT  # a failure half-way leaves nothing behind

    # Keys: one host key for all, one client key that every host accepts.
    ssh-keygen -q -t ed25519 -N '' -f "$dir/host_key" <<< y >/dev/null
    ssh-keygen -q -t ed25519 -N '' -f "$dir/id" <<< y >/dev/null
    cp "$dir/id.pub" "$dir/authorized_keys"
    chmod 600 "$dir/authorized_keys"
    cat > "$dir/sshd_config" <<EOF
Port 22
HostKey $dir/host_key
AuthorizedKeysFile $dir/authorized_keys
PermitRootLogin prohibit-password
PasswordAuthentication no
KbdInteractiveAuthentication no
UsePAM no
StrictModes no
PrintMotd no
AcceptEnv LANG LC_*
Subsystem sftp internal-sftp
# A session whose client stops answering (its host cut off) ends within seconds, and the processes it
# started with it, instead of waiting for TCP to give up after many minutes.
ClientAliveInterval 1
ClientAliveCountMax 3
EOF
    cat > "$dir/ssh_config" <<EOF
Host *
    User root
    IdentityFile $dir/id
    IdentitiesOnly yes
    StrictHostKeyChecking no
    UserKnownHostsFile /dev/null
    BatchMode yes
    LogLevel ERROR
    ConnectTimeout 10
EOF
    printf '#!/bin/sh\nexec ssh -F %s "$@"\n' "$dir/ssh_config" > "$dir/ssh"
    chmod +x "$dir/ssh"
    printf 'export HYDRA_LAUNCHER=ssh\nexport HYDRA_LAUNCHER_EXEC=%s\n' "$dir/ssh" > "$dir/env"
    {
        echo "127.0.0.1 localhost"
        for i in $(seq 1 "$count"); do echo "$SUBNET.$i h$i"; done
    } > "$dir/etc_hosts"
    : > "$dir/hosts"
    for i in $(seq 1 "$count"); do echo "h$i" >> "$dir/hosts"; done
    mkdir -p /run/sshd  # sshd's privilege-separation directory

    local j
    for i in $(seq 1 "$count"); do
        ns=$(host_ns "$i")
        mkdir -p "$dir/h$i" "$dir/node_tmp"
        cat /proc/sys/kernel/random/uuid > "$dir/h$i/boot_id"
        ip netns add "$ns"
        ip netns exec "$ns" sysctl -qw net.ipv6.conf.all.disable_ipv6=1 net.ipv6.conf.default.disable_ipv6=1
        ip -n "$ns" addr add "$SUBNET.$i/32" dev lo  # its own address, even with no other host
        ip -n "$ns" link set lo up
        # Host I's end of the link to host J is named hJ, and carries 169.254.77.I facing 169.254.77.J.
        for j in $(seq 1 $((i - 1))); do
            ip -n "$ns" link add "h$j" type veth peer name "h$i" netns "$(host_ns "$j")"
            ip -n "$ns" addr add "$SUBNET.$i" peer "$SUBNET.$j" dev "h$j"
            ip -n "$(host_ns "$j")" addr add "$SUBNET.$j" peer "$SUBNET.$i" dev "h$i"
            ip -n "$ns" link set "h$j" up
            ip -n "$(host_ns "$j")" link set "h$i" up
        done
    done
    for i in $(seq 1 "$count"); do
        ns=$(host_ns "$i")
        # setsid, ip netns exec, unshare and bash each exec the next, so $! is the sshd itself.
        setsid ip netns exec "$ns" unshare --uts --ipc --mount --propagation private \
            bash "$0" _host "$dir" "$i" < /dev/null > "$dir/h$i/sshd.log" 2>&1 &
        echo $! > "$dir/h$i/sshd.pid"
    done
    # Ready when every host answers over ssh with its own name.
    for i in $(seq 1 "$count"); do
        local answer=""
        for _ in $(seq 1 100); do
            answer=$(run_on 1 "$dir/ssh" -o ConnectTimeout=2 "h$i" hostname 2>/dev/null || true)
            [ "$answer" = "h$i" ] && break
            sleep 0.1
        done
        [ "$answer" = "h$i" ] || { cat "$dir/h$i/sshd.log" >&2; die "h$i does not answer over ssh"; }
    done
    trap - EXIT
    echo "hosts h1..h$count are up; hostfile $dir/hosts; source $dir/env for Hydra's ssh"
}

# Run a command on host I, in its network, UTS, IPC and mount namespaces, in the current directory.
# RUN_EXEC=exec: become the command (`run` does, so a signal sent to its pid reaches the command).
run_on() {
    local i=$1 pid
    shift
    pid=$(host_pid "$i")
    [ -n "$pid" ] && [ -d "/proc/$pid" ] || die "h$i is not up (run \`$0 up $dir\`)"
    ${RUN_EXEC:-} nsenter -t "$pid" -n -u -i -m --wd="$PWD" -- "$@"
}

bytes() {
    local i j count
    count=$(host_count)
    for i in $(seq 1 "$count"); do
        for j in $(seq $((i + 1)) "$count"); do
            ip netns exec "$(host_ns "$i")" sh -c \
                "echo h$i h$j \$(cat /sys/class/net/h$j/statistics/tx_bytes) \$(cat /sys/class/net/h$j/statistics/rx_bytes)"
        done
    done
}

# Set host I's end of its link to host J (every link when J is empty) down or up. A link set down
# at one end is down for both hosts (the peer's end loses its carrier): packets across it vanish,
# as when a cable is pulled or a switch port dies, and TCP on either side hears nothing back.
set_links() {
    local state=$1 i=${2#h} only=${3:-} j count
    count=$(host_count)
    [ "$i" -ge 1 ] 2>/dev/null && [ "$i" -le "$count" ] || die "no host h$i (the cluster has h1..h$count)"
    for j in $(seq 1 "$count"); do
        [ "$j" = "$i" ] && continue
        [ -n "$only" ] && [ "h$j" != "h${only#h}" ] && continue
        ip -n "$(host_ns "$i")" link set "h$j" "$state"
    done
    [ "$state" = up ] || return 0
    # A link just set up may refuse connections for a moment ("No route to host"): wait, up to 10 s, until
    # each mended peer's sshd answers over it.
    for j in $(seq 1 "$count"); do
        [ "$j" = "$i" ] && continue
        [ -n "$only" ] && [ "h$j" != "h${only#h}" ] && continue
        for _ in $(seq 1 100); do
            ip netns exec "$(host_ns "$i")" timeout 1 bash -c "exec 3<>/dev/tcp/$SUBNET.$j/22" 2>/dev/null && break
            sleep 0.1
        done
    done
}

pids() {
    local i pid
    for i in $(seq 1 "$(host_count)"); do
        for pid in $(ip netns pids "$(host_ns "$i")" 2>/dev/null || true); do
            [ -r "/proc/$pid/cmdline" ] || continue
            echo "h$i $pid $(tr '\0' ' ' < "/proc/$pid/cmdline" | cut -c1-200)"
        done
    done
}

case "$action" in
    up) up "$@" ;;
    cut) [ $# -ge 1 ] || usage; set_links down "$@" ;;
    mend) [ $# -ge 1 ] || usage; set_links up "$@" ;;
    pids) pids ;;
    down) down ;;
    run)
        [ $# -ge 2 ] || usage
        host=${1#h}
        shift
        RUN_EXEC=exec run_on "$host" "$@"
        ;;
    bytes) bytes ;;
    *) usage ;;
esac
