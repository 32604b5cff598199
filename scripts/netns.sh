#!/usr/bin/env bash
# Three hosts on one machine: master, netem and slave in network namespaces, joined by veth pairs
# (needs root or CAP_NET_ADMIN, and iproute2's `ip`; docs/realtime.md, "Running on several hosts").
#
#   scripts/netns.sh up [PREFIX]      make PREFIX-master (10.9.1.1), PREFIX-netem (10.9.1.2 and
#                                     10.9.2.2) and PREFIX-slave (10.9.2.1)
#   scripts/netns.sh down [PREFIX]    remove them (and their links)
#   scripts/netns.sh demo [PREFIX]    up, a 10 s run through the rendezvous with the slave's clock
#                                     told to run 3 ms ahead, `telemu offset` on it, down
#
# PREFIX (default telemu) names the namespaces and, with two letters after it, the veth ends: at
# most 10 characters. The run's files go to ./netns-demo.
set -euo pipefail
cmd="${1:-demo}"
p="${2:-telemu}"
[ ${#p} -le 10 ] || { echo "netns.sh: PREFIX must be at most 10 characters" >&2; exit 2; }

up() {
    ip netns add "$p-master"
    ip netns add "$p-netem"
    ip netns add "$p-slave"
    ip link add "${p}mn" type veth peer name "${p}nm"
    ip link add "${p}sn" type veth peer name "${p}ns"
    ip link set "${p}mn" netns "$p-master"
    ip link set "${p}nm" netns "$p-netem"
    ip link set "${p}ns" netns "$p-netem"
    ip link set "${p}sn" netns "$p-slave"
    ip -n "$p-master" addr add 10.9.1.1/24 dev "${p}mn"
    ip -n "$p-netem" addr add 10.9.1.2/24 dev "${p}nm"
    ip -n "$p-netem" addr add 10.9.2.2/24 dev "${p}ns"
    ip -n "$p-slave" addr add 10.9.2.1/24 dev "${p}sn"
    for ns in master netem slave; do
        ip -n "$p-$ns" link set lo up
    done
    ip -n "$p-master" link set "${p}mn" up
    ip -n "$p-netem" link set "${p}nm" up
    ip -n "$p-netem" link set "${p}ns" up
    ip -n "$p-slave" link set "${p}sn" up
}

down() {
    for ns in master netem slave; do
        ip netns del "$p-$ns" 2>/dev/null || true  # its veth ends go with it
    done
}

case "$cmd" in
    up) up || { down; exit 1; } ;;
    down) down ;;
    demo)
        up || { down; exit 1; }
        trap down EXIT
        out="$(pwd)/netns-demo"
        mkdir -p "$out"
        run() { ip netns exec "$p-$1" "$(command -v python3)" -m "telemu.$1" --rendezvous --clock wall --duration 10 --out "$out" "${@:2}"; }
        run slave --bind 10.9.2.1:9000 --peer 10.9.2.2:9002 --clock-offset-ms 3 & slave=$!
        run netem --bind 10.9.1.2:9001 --peer 10.9.1.1:9000 --slave-bind 10.9.2.2:9002 --slave-peer 10.9.2.1:9000 & netem=$!
        run master --bind 10.9.1.1:9000 --peer 10.9.1.2:9001
        wait "$slave" "$netem"
        python3 -m telemu offset "$out" || true
        ;;
    *) echo "usage: scripts/netns.sh up|down|demo [PREFIX]" >&2; exit 2 ;;
esac
