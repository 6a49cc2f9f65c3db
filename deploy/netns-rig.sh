#!/usr/bin/env bash
# camsel: stand-in "hosts" on one Linux machine, as network namespaces (root only; deploy/README.md).
#
#   deploy/netns-rig.sh up NAME [CAMERA_HOSTS]   create NAME-router, NAME-cam1..K (default 2), NAME-ctl
#   deploy/netns-rig.sh cut NAME HOST            pull HOST's cable at the switch (e.g. cam1)
#   deploy/netns-rig.sh restore NAME HOST        plug it back
#   deploy/netns-rig.sh down NAME                kill every process in those namespaces, delete them
#
# NAME-router holds the switch (a bridge) and the router address 10.77.0.1; every other namespace
# has one veth "eth0" into that bridge, 10.77.0.(10+i) for cam<i> and 10.77.0.9 for ctl (coordinator
# and sim). The addresses exist only inside the namespaces and there is no default route: nothing
# in them can reach, or be reached from, the real network. Run a command on a stand-in host with
#   ip netns exec NAME-cam1 deploy/run-host.sh --router tcp/10.77.0.1:7447 ...
set -euo pipefail
PROG="netns-rig.sh"
SUBNET="10.77.0"

die() {
  printf '%s: error: %s\n' "$PROG" "$*" >&2
  exit 2
}

(($# >= 2)) || die "usage: $PROG up NAME [CAMERA_HOSTS] | cut NAME HOST | restore NAME HOST | down NAME"
CMD="$1"
NAME="$2"
[[ "$NAME" =~ ^[A-Za-z0-9_-]{1,20}$ ]] || die "bad NAME '$NAME': 1-20 characters of [A-Za-z0-9_-]"
((EUID == 0)) || die "network namespaces need root"
command -v ip >/dev/null || die "'ip' (iproute2) not found"
R="$NAME-router"

hosts() { # the stand-in hosts of rig NAME other than the router, from the namespaces that exist
  ip netns list | awk '{print $1}' | grep -E "^$NAME-(cam[0-9]+|ctl)\$" | sed "s/^$NAME-//" || true
}

link() { # link NS HOST ADDRESS: veth v-HOST in the switch <-> eth0 in NS
  ip -n "$R" link add "v-$2" type veth peer name eth0 netns "$1"
  ip -n "$R" link set "v-$2" master br0 up
  ip -n "$1" addr add "$3/24" dev eth0
  ip -n "$1" link set lo up
  ip -n "$1" link set eth0 up
}

case "$CMD" in
  up)
    K="${3:-2}"
    [[ "$K" =~ ^[1-9][0-9]?$ ]] || die "CAMERA_HOSTS must be 1..99, got '$K'"
    ! ip netns list | grep -qE "^$R( |\$)" || die "namespace $R exists: '$PROG down $NAME' first"
    trap '"$0" down "$NAME" >/dev/null 2>&1 || true' ERR # half a rig is no rig
    ip netns add "$R"
    ip -n "$R" link set lo up
    ip -n "$R" link add br0 type bridge
    ip -n "$R" addr add "$SUBNET.1/24" dev br0
    ip -n "$R" link set br0 up
    for ((i = 1; i <= K; i++)); do
      ip netns add "$NAME-cam$i"
      link "$NAME-cam$i" "cam$i" "$SUBNET.$((10 + i))"
    done
    ip netns add "$NAME-ctl"
    link "$NAME-ctl" ctl "$SUBNET.9"
    trap - ERR
    printf '%s: router host %s (router endpoint tcp/%s.1:7447), hosts %s\n' "$PROG" "$R" "$SUBNET" \
      "$(hosts | sed "s/^/$NAME-/" | tr '\n' ' ')"
    ;;
  cut | restore)
    (($# == 3)) || die "usage: $PROG $CMD NAME HOST (e.g. cam1)"
    state=down
    [[ "$CMD" == cut ]] || state=up
    ip -n "$R" link set "v-$3" "$state" || die "no host '$3' in rig $NAME"
    ;;
  down)
    for ns in $(hosts | sed "s/^/$NAME-/") "$R"; do
      ip netns list | grep -qE "^$ns( |\$)" || continue
      pids="$(ip netns pids "$ns" 2>/dev/null || true)"
      [[ -z "$pids" ]] || kill -KILL $pids 2>/dev/null || true
      ip netns del "$ns"
    done
    ;;
  *) die "unknown command '$CMD' (up, cut, restore, down)" ;;
esac
