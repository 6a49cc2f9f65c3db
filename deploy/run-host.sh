#!/usr/bin/env bash
# camsel: start this host's share of a multi-host run against one Zenoh router (deploy/README.md).
#
#   deploy/run-host.sh --router tcp/HOST:7447 --spec run.json [--cameras 0-24] [--per-process K]
#       [--coordinator] [--sim] [--auth-dir DIR] [--logs DIR] [--dry-run] [--topology]
#
# The run is described once, in run.json (camsel launch --prepare writes it, the rig inside): every
# host gets a copy of that one file, and every node reads it (--spec). This script
# passes each child only what differs per process: the router, its camera ids, its credentials.
# Starts the given camera ids (one camnode process per camera, or K per process with camnode
# --ids), optionally the coordinator and/or the sim, every one a Zenoh client of --router. Each
# child runs in its own process group, logs to DIR/<name>.log, and its pid is written to DIR/pids
# ("name pid" per line). The script waits for every child; on SIGINT/SIGTERM it stops exactly its
# own children (TERM to each process group, KILL after a grace period). Exit status: 0 if every
# child exited 0, else the first non-zero child status (130/143 when interrupted), 2 on bad input.
# Executables: <repo>/.venv/bin/{camnode,coordinator,sim} if present, else those on PATH.
set -euo pipefail
set -m # job control: every background child gets its own process group (pgid = pid)

PROG="run-host.sh"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/.." && pwd)"
VENV_BIN="$REPO/.venv/bin"
GRACE_S=5

usage() {
  cat <<'EOF'
usage: deploy/run-host.sh --router tcp/HOST:PORT --spec FILE [options]

the run (the same file on every host):
  --spec FILE           the run's description, run.json (camsel launch --prepare): run id, rig,
                        parameters, pace, budget, clock and every node setting; relative paths in
                        it (the sim's outputs, a rig file) are taken from its folder

what to start on this host (at least one):
  --cameras IDS         camera ids, e.g. 0-24 or 0-9,20,30-31 (one camnode process each)
  --per-process K       host K cameras per camnode process (camnode --ids), default 1
  --coordinator         start the coordinator
  --sim                 start the sim (it writes the outputs the spec names)

other:
  --auth-dir DIR        secured router (camsel secure): each child authenticates with its own
                        credentials file DIR/<name>.json (camnode-<lowest id>, coordinator, sim)
  --logs DIR            logs and the pids file (default: camsel-logs/RUN-HOSTNAME)
  --dry-run             print the commands, start nothing
  --topology            print the keys this host's processes send and receive (camsel topology
                        for their roles), start nothing: what a router's access rules must allow
  -h, --help            this text
EOF
}

die() {
  printf '%s: error: %s\n' "$PROG" "$*" >&2
  exit 2
}

need() { # option value-count check: need OPTION NUMBER-OF-ARGS-LEFT
  if (($2 < 2)); then die "$1 needs a value"; fi
}

ROUTER=""
SPEC=""
CAMERAS=""
PER_PROCESS=1
COORDINATOR=0
SIM=0
LOGS=""
AUTH_DIR=""
DRY_RUN=0
TOPOLOGY=0

while (($# > 0)); do
  case "$1" in
    --router) need "$1" $#; ROUTER="$2"; shift 2 ;;
    --spec) need "$1" $#; SPEC="$2"; shift 2 ;;
    --cameras) need "$1" $#; CAMERAS="$2"; shift 2 ;;
    --per-process) need "$1" $#; PER_PROCESS="$2"; shift 2 ;;
    --coordinator) COORDINATOR=1; shift ;;
    --sim) SIM=1; shift ;;
    --logs) need "$1" $#; LOGS="$2"; shift 2 ;;
    --auth-dir) need "$1" $#; AUTH_DIR="$2"; shift 2 ;;
    --dry-run) DRY_RUN=1; shift ;;
    --topology) TOPOLOGY=1; shift ;;
    -h | --help) usage; exit 0 ;;
    *) die "unknown argument '$1' (see --help)" ;;
  esac
done

# ---- checks (the nodes read and check the spec; these catch the common slips early) -------------
[[ -n "$ROUTER" ]] || die "--router tcp/HOST:PORT is required"
[[ "$ROUTER" =~ ^(tcp|tls)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):[0-9]{1,5}$ ]] ||
  die "bad --router '$ROUTER': expected tcp/HOST:PORT, e.g. tcp/192.168.10.1:7447 (tls/ with --auth-dir)"
[[ -n "$SPEC" ]] || die "--spec FILE is required (the same run.json on every host: camsel launch --prepare)"
[[ -f "$SPEC" ]] || die "run spec '$SPEC' not found"
if ! [[ "$PER_PROCESS" =~ ^[0-9]+$ ]] || ((10#$PER_PROCESS < 1)); then
  die "--per-process must be an integer >= 1, got '$PER_PROCESS'"
fi
PER_PROCESS=$((10#$PER_PROCESS))
[[ -z "$AUTH_DIR" || -d "$AUTH_DIR" ]] || die "--auth-dir '$AUTH_DIR' is not a directory"
if [[ -z "$CAMERAS" && "$COORDINATOR" == 0 && "$SIM" == 0 ]]; then
  die "nothing to start: give --cameras IDS, --coordinator and/or --sim"
fi

# Camera ids: "0-24" or "0-9,20,30-31" -> ascending unique list.
IDS=()
if [[ -n "$CAMERAS" ]]; then
  [[ "$CAMERAS" =~ ^[0-9]+(-[0-9]+)?(,[0-9]+(-[0-9]+)?)*$ ]] ||
    die "bad --cameras '$CAMERAS': expected e.g. 3, 0-24 or 0-9,20"
  ALL_IDS=()
  IFS=',' read -r -a PARTS <<<"$CAMERAS"
  for part in "${PARTS[@]}"; do
    lo=$((10#${part%-*}))
    hi=$((10#${part#*-}))
    ((hi >= lo)) || die "bad --cameras range '$part'"
    for ((j = lo; j <= hi; j++)); do ALL_IDS+=("$j"); done
  done
  mapfile -t IDS < <(printf '%s\n' "${ALL_IDS[@]}" | sort -n -u)
fi

exe() { # the venv's console script if present, else the one on PATH
  if [[ -x "$VENV_BIN/$1" ]]; then
    printf '%s\n' "$VENV_BIN/$1"
  elif command -v "$1" >/dev/null 2>&1; then
    command -v "$1"
  elif ((DRY_RUN)); then
    printf '%s\n' "$1"
  else
    die "'$1' not found: neither $VENV_BIN/$1 nor on PATH (pip install -e . in a venv)"
  fi
}
CAMNODE="$(exe camnode)"
COORD="$(exe coordinator)"
SIMEXE="$(exe sim)"

if ((TOPOLOGY)); then # the routes of this host's roles, from the one table the nodes keep
  ROLES=()
  ((${#IDS[@]} == 0)) || ROLES+=(--role camnode)
  ((COORDINATOR == 0)) || ROLES+=(--role coordinator)
  ((SIM == 0)) || ROLES+=(--role sim)
  exec "$(exe camsel)" topology --spec "$SPEC" "${ROLES[@]}"
fi

COMMON=(--spec "$SPEC" --connect "$ROUTER")

# Every child's credentials file must be there before the first child starts.
if [[ -n "$AUTH_DIR" ]]; then
  NEED=()
  for ((i = 0; i < ${#IDS[@]}; i += PER_PROCESS)); do NEED+=("camnode-${IDS[i]}"); done
  ((COORDINATOR == 0)) || NEED+=(coordinator)
  ((SIM == 0)) || NEED+=(sim)
  for name in "${NEED[@]}"; do
    [[ -f "$AUTH_DIR/$name.json" ]] ||
      die "no credentials for $name: '$AUTH_DIR/$name.json' not found (generate them with camsel secure)"
  done
fi

# ---- children ----------------------------------------------------------------------------------
PIDS=()
NAMES=()
PIDFILE=""
if ((DRY_RUN == 0)); then
  # The run id, read from the spec for the default name only (the nodes parse the file properly).
  RUN="$(grep -o '"run": *"[A-Za-z0-9_.-]*"' "$SPEC" | head -n 1 | sed 's/.*"\([^"]*\)"$/\1/' || true)"
  LOGS="${LOGS:-camsel-logs/${RUN:-run}-$(hostname -s 2>/dev/null || echo host)}"
  mkdir -p "$LOGS"
  PIDFILE="$LOGS/pids"
  : >"$PIDFILE"
fi

stop_all() { # TERM every child's process group, wait bounded, then KILL what is left
  local pid deadline
  local -a alive
  ((${#PIDS[@]} > 0)) || return 0
  for pid in "${PIDS[@]}"; do kill -TERM -- "-$pid" 2>/dev/null || true; done
  deadline=$((SECONDS + GRACE_S))
  while :; do
    alive=()
    for pid in "${PIDS[@]}"; do
      if kill -0 -- "-$pid" 2>/dev/null; then alive+=("$pid"); fi
    done
    ((${#alive[@]} > 0)) || break
    if ((SECONDS >= deadline)); then
      printf '%s: killing process group(s) %s\n' "$PROG" "${alive[*]}" >&2
      for pid in "${alive[@]}"; do kill -KILL -- "-$pid" 2>/dev/null || true; done
      break
    fi
    sleep 0.1 # bounded poll of our own process groups (GRACE_S at most)
  done
  for pid in "${PIDS[@]}"; do wait "$pid" 2>/dev/null || true; done
}

on_signal() {
  trap - INT TERM
  printf '%s: %s: stopping %d child process(es)\n' "$PROG" "$1" "${#PIDS[@]}" >&2
  stop_all
  PIDS=()
  if [[ "$1" == INT ]]; then exit 130; fi
  exit 143
}
trap 'on_signal INT' INT
trap 'on_signal TERM' TERM
trap 'stop_all' EXIT # a failure half-way through start-up leaves nothing behind

auth() { # auth NAME: the --auth option of child NAME, one word a line (none without --auth-dir)
  [[ -z "$AUTH_DIR" ]] || printf '%s\n' --auth "$AUTH_DIR/$1.json"
}

start() { # start NAME COMMAND...: background, own process group, log file, pid recorded
  local name="$1" arg line=""
  shift
  if ((DRY_RUN)); then
    for arg in "$@"; do # shell-quoted only where needed, so the line can be pasted
      if [[ "$arg" =~ ^[A-Za-z0-9_./:=,@%+-]+$ ]]; then line+="$arg "; else line+="$(printf '%q' "$arg") "; fi
    done
    printf '%s\n' "${line% }"
    return 0
  fi
  "$@" >"$LOGS/$name.log" 2>&1 </dev/null &
  PIDS+=("$!")
  NAMES+=("$name")
  printf '%s %s\n' "$name" "$!" >>"$PIDFILE"
  printf '%s: started %s (pid %s), log %s\n' "$PROG" "$name" "$!" "$LOGS/$name.log" >&2
}

for ((i = 0; i < ${#IDS[@]}; i += PER_PROCESS)); do
  group=("${IDS[@]:i:PER_PROCESS}")
  if ((${#group[@]} == 1)); then
    who=(--id "${group[0]}")
  else
    who=(--ids "$(IFS=','; printf '%s' "${group[*]}")")
  fi
  mapfile -t AUTH < <(auth "camnode-${group[0]}")
  start "camnode-${group[0]}" "$CAMNODE" "${who[@]}" "${COMMON[@]}" "${AUTH[@]}"
done
if ((COORDINATOR)); then
  mapfile -t AUTH < <(auth coordinator)
  start coordinator "$COORD" "${COMMON[@]}" "${AUTH[@]}"
fi
if ((SIM)); then
  mapfile -t AUTH < <(auth sim)
  start sim "$SIMEXE" "${COMMON[@]}" "${AUTH[@]}"
fi
if ((DRY_RUN)); then
  trap - EXIT
  exit 0
fi

# ---- wait ----------------------------------------------------------------------------------------
# Nodes exit 0 on the sim's stop command at the end of the run; a failed child does not stop the
# others (the run goes on without it, the coordinator reports it missing).
rc=0
for k in "${!PIDS[@]}"; do
  status=0
  wait "${PIDS[k]}" || status=$?
  printf '%s: %s exited %d\n' "$PROG" "${NAMES[k]}" "$status" >&2
  if ((status != 0 && rc == 0)); then rc=$status; fi
done
PIDS=()
trap - EXIT
exit "$rc"
