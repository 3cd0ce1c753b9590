#!/usr/bin/env bash
# deploy/netns.sh: fly a swarm across N test "hosts" on this machine, each host a Linux
# network namespace on one private bridge: the router in host 0, the world in host 1,
# the agents spread round-robin over hosts 2..N-1. Needs root and iproute2.
#
#   sudo deploy/netns.sh hex-straight                                  # 3 hosts, lockstep
#   sudo deploy/netns.sh --hosts 5 --engine realtime v-straight --set duration_s=20
#   sudo deploy/netns.sh --clean                                       # remove leftovers only
#
# Network: namespace <prefix>-sw holds the bridge br0 (no address); host i is namespace
# <prefix>-h<i> with eth0 = <subnet>.<i+1>/24, a veth whose peer p<i> is a port of br0.
# No default route, no forwarding, no address in the root namespace: the hosts reach
# each other and nothing else. Everything runs "by hand" as in deploy/README.md:
#   (root ns)    swarm keys KEYS --formation F --run ID        (KEYS: mktemp -d, 0700)
#   <prefix>-h0: swarm router --listen tcp/0.0.0.0:<port> --secure KEYS (reached as <subnet>.1)
#   <prefix>-h1: swarm world SCENARIO --connect tcp/<subnet>.1:<port> --run ID --out DIR
#                    --key KEYS/world.json5
#   <prefix>-hK: swarm agent --id N --connect tcp/<subnet>.1:<port> --run ID
#                    --key KEYS/uav-N.json5
# The key set is made for this run only (the scenario's formation, the run id) in a
# private temporary directory ($TMPDIR), and removed on every exit. --tls: the router
# listens on tls/0.0.0.0:<port> and is reached as tls/<subnet>.1:<port> (its certificate
# names <subnet>.1). --insecure: no key set, router --insecure (anyone may join).
# Start-up waits on readiness only (the router's "ready" line; the world and the agents
# wait for each other's liveliness tokens themselves). On success the run directory
# gets the processes' logs under logs/ and its path is the only line on stdout
# (progress goes to stderr); on failure the logs are kept in DIR.failed/logs/. Every
# process is stopped, every namespace and the key set removed on exit, on error and on
# Ctrl-C; leftovers of a crashed run with the same prefix are removed first.
set -Eeuo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(dirname "$HERE")"

usage() {
    cat <<EOF
usage: $(basename "$0") [options] SCENARIO [world options] [-- more world options]
       $(basename "$0") [--prefix P] --clean

  SCENARIO              built-in scenario name or scenario TOML (as for 'swarm world')
  --hosts N             hosts (namespaces) to build, >= 3 (default 3)
  --engine E            lockstep (default) or realtime
  --out DIR             run directory (default runs/netns-<scenario>-<time>); must not exist
  --run ID              run id (default netns-<scenario>-<pid>)
  --prefix P            namespace name prefix (default swnet): <P>-sw, <P>-h0 ...
  --subnet A.B.C        the hosts' /24 (default 10.77.0): host i is A.B.C.<i+1>
  --port P              router port (default 7447)
  --tls                 the router listens on tls/ (its certificate for <subnet>.1)
  --insecure            no key set: router --insecure, no --key (anyone reaching the
                        router could join and steer the swarm; for comparisons only)
  --python PATH         interpreter with the project installed (default \$SWARM_PYTHON,
                        else python3)
  --timeout-s S         start-up timeout of the router, world and agents (default 60)
  --run-timeout-s S     give up on the run after S s (default: from the scenario's duration)
  --clean               remove the namespaces (and their processes) of prefix P, and
                        the key sets of its runs left in \$TMPDIR, and exit
  world options         --set SECTION.KEY=VALUE, --seed N, --no-figures, --no-record are
                        passed to 'swarm world' (and used to resolve the UAV ids)
EOF
}

say() { printf '%s netns: %s\n' "$(date +%H:%M:%S)" "$*" >&2; }
die() { say "error: $*"; exit 1; }

HOSTS=3 ENGINE=lockstep OUT="" RUN="" PREFIX=swnet SUBNET=10.77.0 PORT=7447
PY="${SWARM_PYTHON:-python3}" TIMEOUT_S=60 RUN_TIMEOUT_S="" CLEAN_ONLY=0 SCENARIO=""
TLS=0 INSECURE=0
WORLD_ARGS=()
need() { [[ $# -ge 2 && -n "$2" ]] || die "$1 needs a value"; }
while [[ $# -gt 0 ]]; do
    case "$1" in
        -h|--help) usage; exit 0 ;;
        --hosts) need "$@"; HOSTS=$2; shift 2 ;;
        --engine) need "$@"; ENGINE=$2; shift 2 ;;
        --out) need "$@"; OUT=$2; shift 2 ;;
        --run) need "$@"; RUN=$2; shift 2 ;;
        --prefix) need "$@"; PREFIX=$2; shift 2 ;;
        --subnet) need "$@"; SUBNET=$2; shift 2 ;;
        --port) need "$@"; PORT=$2; shift 2 ;;
        --python) need "$@"; PY=$2; shift 2 ;;
        --timeout-s) need "$@"; TIMEOUT_S=$2; shift 2 ;;
        --run-timeout-s) need "$@"; RUN_TIMEOUT_S=$2; shift 2 ;;
        --tls) TLS=1; shift ;;
        --insecure) INSECURE=1; shift ;;
        --clean) CLEAN_ONLY=1; shift ;;
        --set|--seed) need "$@"; WORLD_ARGS+=("$1" "$2"); shift 2 ;;
        --no-figures|--no-record) WORLD_ARGS+=("$1"); shift ;;
        --) shift; WORLD_ARGS+=("$@"); break ;;
        -*) usage >&2; die "unknown option $1" ;;
        *) [[ -z "$SCENARIO" ]] || die "one scenario only (got $SCENARIO and $1)"
           SCENARIO=$1; shift ;;
    esac
done

[[ "$PREFIX" =~ ^[A-Za-z0-9][A-Za-z0-9_.]{0,23}$ ]] || die "bad --prefix $PREFIX"
[[ $EUID -eq 0 ]] || die "needs root (network namespaces)"
command -v ip >/dev/null || die "needs iproute2 (ip)"
ip netns list >/dev/null 2>&1 || die "'ip netns' is unavailable"

SW="$PREFIX-sw"
declare -A PIDS=()      # name -> pid of a process this script started
LOGS="" DONE=0 TIMER="" LOCKED=0 MAIN_PID=$$ KEYS=""
KEYS_TMP="$(realpath -m "${TMPDIR:-/tmp}")" KEYS_NAME="swarm-netns-$PREFIX-keys"  # KEYS: mktemp -d there

# ------------------------------------------------------------------ teardown
ours() {  # the namespaces of this prefix, leftovers included
    ip netns list 2>/dev/null | awk '{print $1}' | grep -E "^${PREFIX//./\\.}-(sw|h[0-9]+)\$" || true
}

live() {  # live PID: the process exists and is not a zombie (exited, not yet reaped)
    local stat
    stat=$(cat "/proc/$1/stat" 2>/dev/null) || return 1
    stat=${stat##*) }
    [[ ${stat:0:1} != Z ]]
}

wait_gone() {  # wait_gone SECONDS PID...: until none of the pids runs
    local deadline=$((SECONDS + $1)) p alive; shift
    while true; do
        alive=0
        for p in "$@"; do if live "$p"; then alive=1; break; fi; done
        [[ $alive -eq 0 || $SECONDS -ge $deadline ]] && return 0
        sleep 0.05
    done
}

signal_pids() {  # signal_pids SIG PID...
    local sig=$1 p; shift
    for p in "$@"; do kill "-$sig" "$p" 2>/dev/null || true; done
}

stop_group() {  # stop_group NAME...: SIGTERM those still running, SIGKILL after 5 s
    local name pids=() names=()
    for name in "$@"; do
        if [[ -n "${PIDS[$name]:-}" ]] && live "${PIDS[$name]}"; then
            pids+=("${PIDS[$name]}"); names+=("$name")
        fi
    done
    [[ ${#pids[@]} -gt 0 ]] || return 0
    if [[ ${#names[@]} -le 4 ]]; then say "stopping ${names[*]}"; else say "stopping ${#names[@]} agents"; fi
    signal_pids TERM "${pids[@]}"
    signal_pids CONT "${pids[@]}"  # a stopped process must run to exit
    wait_gone 5 "${pids[@]}"
    signal_pids KILL "${pids[@]}"
    wait_gone 5 "${pids[@]}"
}

stop_children() {  # the world first, then the agents, the router last; reap them all
    local name others=()
    if [[ -n "$TIMER" ]]; then kill "$TIMER" 2>/dev/null || true; fi
    # The world alone first: signalled while its peers vanish (all UAVs lost, so its
    # lockstep loop never yields), it may miss the signal and finish the run.
    stop_group world
    for name in "${!PIDS[@]}"; do [[ $name == world || $name == router ]] || others+=("$name"); done
    if [[ ${#others[@]} -gt 0 ]]; then stop_group "${others[@]}"; fi
    stop_group router
    wait 2>/dev/null || true
}

teardown_netns() {  # idempotent: kill what still runs in our namespaces, delete them
    local ns pids=()
    for ns in $(ours); do
        mapfile -t pids < <(ip netns pids "$ns" 2>/dev/null || true)
        if [[ ${#pids[@]} -gt 0 ]]; then
            signal_pids TERM "${pids[@]}"; wait_gone 5 "${pids[@]}"
            signal_pids KILL "${pids[@]}"; wait_gone 5 "${pids[@]}"
        fi
        ip netns del "$ns" 2>/dev/null || say "warning: could not delete namespace $ns"
    done
}

remove_keys() {  # the run's key set (its processes are stopped first)
    if [[ -n "$KEYS" ]]; then
        rm -rf -- "$KEYS" || say "warning: could not remove the key set $KEYS"
        KEYS=""
    fi
}

remove_stale_keys() {  # key sets of earlier runs of this prefix killed before their clean-up
    local d
    for d in "$KEYS_TMP/$KEYS_NAME".*; do
        if [[ -d "$d" && ! -L "$d" ]]; then say "removing the key set of an earlier run: $d"; rm -rf -- "$d"; fi
    done
}

keep_failed_logs() {
    [[ -n "$LOGS" && -d "$LOGS" ]] || return 0
    local dst="${OUT}.failed" k=1
    while [[ -e "$dst" ]]; do k=$((k + 1)); dst="${OUT}.failed-$k"; done
    mkdir -p "$dst" && mv "$LOGS" "$dst/logs" && say "logs kept in $dst/logs"
}

on_exit() {
    local rc=$?
    trap - EXIT
    trap '' INT TERM HUP  # a second Ctrl-C must not cut the clean-up short
    set +e
    stop_children
    remove_keys
    if [[ $LOCKED -eq 1 ]]; then  # never touch the namespaces of a run that holds the lock
        teardown_netns
        [[ -z "$(ours)" ]] || say "warning: namespaces left: $(ours | tr '\n' ' ')"
    fi
    if [[ $DONE -eq 0 && $CLEAN_ONLY -eq 0 ]]; then
        [[ $rc -eq 0 ]] && rc=1
        keep_failed_logs
    fi
    exit "$rc"
}

on_signal() { say "interrupted by SIG$1"; exit $((128 + $2)); }

trap on_exit EXIT
trap 'on_signal INT 2' INT
trap 'on_signal TERM 15' TERM
trap 'on_signal HUP 1' HUP

# one run per prefix at a time: the clean-up of a second one would kill the first's
mkdir -p /run/lock
exec {LOCK_FD}>"/run/lock/swarm-netns-$PREFIX.lock"
flock -n "$LOCK_FD" || { DONE=1; die "another $(basename "$0") with prefix $PREFIX is running"; }
LOCKED=1

if [[ $CLEAN_ONLY -eq 1 ]]; then
    left=$(ours | tr '\n' ' ')
    teardown_netns
    remove_stale_keys
    say "removed: ${left:-nothing}"
    DONE=1
    exit 0
fi

# ------------------------------------------------------------------ arguments
[[ -n "$SCENARIO" ]] || { usage >&2; die "no scenario"; }
[[ "$HOSTS" =~ ^[0-9]+$ && $HOSTS -ge 3 && $HOSTS -le 250 ]] || die "--hosts must be 3..250"
[[ "$ENGINE" == lockstep || "$ENGINE" == realtime ]] || die "--engine: lockstep or realtime"
[[ "$SUBNET" =~ ^10\.([0-9]{1,3})\.([0-9]{1,3})$ && ${BASH_REMATCH[1]} -le 255 \
   && ${BASH_REMATCH[2]} -le 255 ]] || die "--subnet must be a private 10.X.Y (a /24 in the namespaces)"
[[ "$TIMEOUT_S" =~ ^[0-9]+(\.[0-9]*)?$ && ${TIMEOUT_S%.*} -ge 1 ]] || die "bad --timeout-s $TIMEOUT_S"
[[ "$PORT" =~ ^[0-9]+$ && $PORT -ge 1 && $PORT -le 65535 ]] || die "bad --port $PORT"
[[ $TLS -eq 0 || $INSECURE -eq 0 ]] || die "--tls needs the key set: not with --insecure"
command -v "$PY" >/dev/null || die "no python at $PY (use --python or SWARM_PYTHON)"
PY="$(command -v "$PY")"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1

# resolve the scenario as the world will (same parser, same overrides): its length and
# ids, and its formation as 'swarm keys --formation' takes it (a built-in name, 'v:K' or
# the formation file's absolute path)
{ read -r DURATION IDS && IFS= read -r FORMATION; } < <("$PY" - "$SCENARIO" "${WORLD_ARGS[@]}" <<'PYEOF'
import sys
from pathlib import Path
from swarm.cli import build_parser
from swarm.core.errors import SwarmError
from swarm.core.formation import builtin_formations
from swarm.runtime.commands import load_world_scenario
try:
    args = build_parser().parse_args(["world", sys.argv[1], "--connect", "tcp/127.0.0.1:1",
                                      *sys.argv[2:]])
    s, _ = load_world_scenario(args)
    ref = s.formation
    if not (ref.startswith("v:") or ref in builtin_formations()):
        ref = str((Path(s.base_dir) / ref).resolve())
    print(s.duration_s, *[int(i) for i in s.flight_formation.ids])
    print(ref)
except SwarmError as e:
    sys.exit(f"netns: {e}")
PYEOF
) || true
[[ -n "${IDS:-}" && -n "${FORMATION:-}" ]] || { DONE=1; die "cannot resolve scenario $SCENARIO"; }
read -ra IDS <<<"$IDS"

SAFE_NAME="$(basename "$SCENARIO" .toml | tr -c 'A-Za-z0-9_.\n-' '-')"
[[ -n "$RUN" ]] || RUN="netns-${SAFE_NAME:0:32}-$$"
[[ -n "$OUT" ]] || OUT="runs/netns-$SAFE_NAME-$(date +%Y%m%d-%H%M%S)"
OUT="$(realpath -m "$OUT")"
[[ ! -e "$OUT" ]] || { DONE=1; die "--out $OUT already exists"; }
if [[ -z "$RUN_TIMEOUT_S" ]]; then  # as 'swarm run' allows, plus the start-up
    if [[ $ENGINE == lockstep ]]; then
        RUN_TIMEOUT_S=$(awk -v d="$DURATION" -v t="$TIMEOUT_S" 'BEGIN{x=10*d; if(x<120)x=120; print int(x+t)}')
    else
        RUN_TIMEOUT_S=$(awk -v d="$DURATION" -v t="$TIMEOUT_S" 'BEGIN{print int(1.5*d+60+t)}')
    fi
fi

[[ "$RUN_TIMEOUT_S" =~ ^[0-9]+(\.[0-9]*)?$ ]] || die "bad --run-timeout-s $RUN_TIMEOUT_S"
RUN_TIMEOUT_S=${RUN_TIMEOUT_S%.*}

# ------------------------------------------------------------------ the key set
remove_stale_keys
if [[ $INSECURE -eq 1 ]]; then
    say "INSECURE (--insecure): no key set; anyone reaching the router could join the run"
    ROUTER_SEC=(--insecure)
else
    # mktemp -d: a new directory, mode 0700, that only this run uses
    [[ -d "$KEYS_TMP" ]] || die "no temporary directory $KEYS_TMP (TMPDIR)"
    KEYS=$(mktemp -d "$KEYS_TMP/$KEYS_NAME.XXXXXXXX")
    chmod 700 "$KEYS"
    SANS=()
    [[ $TLS -eq 0 ]] || SANS=(--san "$SUBNET.1")
    "$PY" -m swarm keys "$KEYS" --formation "$FORMATION" --run "$RUN" "${SANS[@]}" >/dev/null \
        || die "cannot make the key set (swarm keys $KEYS --formation $FORMATION --run $RUN)"
    say "key set for formation $FORMATION, run $RUN in $KEYS"
    ROUTER_SEC=(--secure "$KEYS")
fi

# ------------------------------------------------------------------ the network
LEFT=$(ours | tr '\n' ' ')
if [[ -n "$LEFT" ]]; then say "removing leftovers of an earlier run: $LEFT"; teardown_netns; fi

say "building $HOSTS hosts on $SUBNET.0/24 (bridge in $SW)"
ip netns add "$SW"
ip -n "$SW" link set lo up
ip -n "$SW" link add br0 type bridge
ip -n "$SW" link set br0 up
for ((i = 0; i < HOSTS; i++)); do
    ns="$PREFIX-h$i"
    ip netns add "$ns"
    ip -n "$ns" link set lo up
    ip -n "$ns" link add eth0 type veth peer name "p$i" netns "$SW"
    ip -n "$SW" link set "p$i" master br0
    ip -n "$SW" link set "p$i" up
    ip -n "$ns" addr add "$SUBNET.$((i + 1))/24" dev eth0
    ip -n "$ns" link set eth0 up
done
PROTO=tcp
[[ $TLS -eq 0 ]] || PROTO=tls
ROUTER_EP="$PROTO/$SUBNET.1:$PORT"

# ------------------------------------------------------------------ the processes
LOGS="${OUT}.netns-logs"
rm -rf "$LOGS"
mkdir -p "$LOGS"
printf 'name\tnamespace\taddress\tpid\n' >"$LOGS/hosts.tsv"  # who ran where

start() {  # start NAME NAMESPACE SWARM-ARGS...: one 'python -m swarm ...' in a namespace
    local name=$1 ns=$2; shift 2
    # setsid: its own session, so a Ctrl-C reaches this script only (whose trap stops the
    # children in order); SWARM_PARENT_PID: the child gets SIGTERM if this script dies,
    # even by SIGKILL (PR_SET_PDEATHSIG). Neither forks: the pid is the python's.
    SWARM_PARENT_PID=$MAIN_PID setsid ip netns exec "$ns" "$PY" -m swarm "$@" \
        </dev/null >"$LOGS/$name.log" 2>&1 {LOCK_FD}>&- &
    PIDS[$name]=$!
    printf '%s\t%s\t%s\t%s\n' "$name" "$ns" "$SUBNET.$((${ns##*-h} + 1))" "$!" >>"$LOGS/hosts.tsv"
}

tail_log() { tail -n 25 "$LOGS/$1.log" 2>/dev/null | sed 's/^/    /' >&2 || true; }

start router "$PREFIX-h0" router --listen "$PROTO/0.0.0.0:$PORT" "${ROUTER_SEC[@]}"  # as on a real host
deadline=$((SECONDS + ${TIMEOUT_S%.*}))
until grep -q '^ready ' "$LOGS/router.log" 2>/dev/null; do
    if ! live "${PIDS[router]}"; then
        wait "${PIDS[router]}" && rc=0 || rc=$?
        say "router exited with status $rc before it was ready:"; tail_log router; exit 1
    fi
    [[ $SECONDS -lt $deadline ]] || { say "router not ready in ${TIMEOUT_S} s:"; tail_log router; exit 1; }
    sleep 0.05
done
say "router on $ROUTER_EP in $PREFIX-h0"

key=()
[[ -z "$KEYS" ]] || key=(--key "$KEYS/world.json5")
start world "$PREFIX-h1" world "$SCENARIO" --connect "$ROUTER_EP" --engine "$ENGINE" \
    --run "$RUN" --out "$OUT" --timeout-s "$((${TIMEOUT_S%.*} + 5))" "${key[@]}" \
    "${WORLD_ARGS[@]}"
AGENT_HOSTS=$((HOSTS - 2))
for k in "${!IDS[@]}"; do
    uid=${IDS[$k]}
    key=()
    [[ -z "$KEYS" ]] || key=(--key "$KEYS/uav-$uid.json5")  # its own key only
    start "agent-$uid" "$PREFIX-h$((2 + k % AGENT_HOSTS))" agent --id "$uid" \
        --connect "$ROUTER_EP" --run "$RUN" --timeout-s "$TIMEOUT_S" "${key[@]}"
done
say "run $RUN ($ENGINE): world in $PREFIX-h1, ${#IDS[@]} agents on hosts 2..$((HOSTS - 1))"

timer() {  # timer SECONDS: a child that ends after SECONDS, or within 1 s of this script
    local end=$((SECONDS + $1))
    ( exec {LOCK_FD}>&- </dev/null
      while ((SECONDS < end)) && live "$MAIN_PID"; do sleep 1; done ) &
    TIMER=$!
}

# wait for the world to end; any other process ending first is looked at
timer "$RUN_TIMEOUT_S"
world_rc=""
running() {  # the pids of the children still to be reaped
    local name out=()
    for name in "${!PIDS[@]}"; do
        if [[ -z "${REAPED[$name]:-}" ]]; then out+=("${PIDS[$name]}"); fi
    done
    echo "${out[@]}"
}
declare -A REAPED=()
name_of() {
    local n
    for n in "${!PIDS[@]}"; do if [[ "${PIDS[$n]}" == "$1" ]]; then echo "$n"; fi; done
}

reap_one() {  # wait for one of the given pids (or the timer); sets GOT_NAME and GOT_RC
    local pid rc
    # shellcheck disable=SC2046
    if wait -n -p pid "$TIMER" "$@" 2>/dev/null; then rc=0; else rc=$?; fi
    if [[ -n "$pid" && "$pid" == "$TIMER" ]]; then GOT_NAME=timer; GOT_RC=$rc; TIMER=""; return; fi
    GOT_NAME=""
    [[ -n "$pid" ]] && GOT_NAME=$(name_of "$pid")
    if [[ -z "$GOT_NAME" ]]; then  # bash lost track of it: find a child that has ended
        local n
        for n in "${!PIDS[@]}"; do
            if [[ -z "${REAPED[$n]:-}" ]] && ! live "${PIDS[$n]}"; then
                GOT_NAME=$n; wait "${PIDS[$n]}" 2>/dev/null && rc=0 || rc=$?; break
            fi
        done
        if [[ -z "$GOT_NAME" ]]; then
            if [[ -n "$TIMER" ]] && ! live "$TIMER"; then GOT_NAME=timer; TIMER=""; fi
            GOT_RC=0; sleep 0.1; return  # nothing ended: look again
        fi
    fi
    GOT_RC=$rc; REAPED[$GOT_NAME]=$rc
}

while [[ -z "$world_rc" ]]; do
    # shellcheck disable=SC2046
    reap_one $(running)
    case "$GOT_NAME" in
        timer) say "the run did not finish within $RUN_TIMEOUT_S s; world log:"; tail_log world; exit 1 ;;
        world) world_rc=$GOT_RC ;;
        router) say "router exited with status $GOT_RC during the run:"; tail_log router; exit 1 ;;
        agent-*)
            # killed by a signal (>128): a lost UAV, the world records it and goes on
            if [[ $GOT_RC -ne 0 && $GOT_RC -le 128 ]]; then
                say "$GOT_NAME exited with status $GOT_RC:"; tail_log "$GOT_NAME"; exit 1
            fi
            if [[ $GOT_RC -ne 0 ]]; then say "$GOT_NAME killed (status $GOT_RC): lost"; fi
            ;;
    esac
done
if [[ $world_rc -ne 0 ]]; then say "world exited with status $world_rc:"; tail_log world; exit 1; fi
[[ -f "$OUT/metrics.json" ]] || die "the world exited 0 but $OUT has no metrics.json"
say "world done"

# agents leave by themselves after the last tick; stragglers are stopped after 10 s
kill "$TIMER" 2>/dev/null || true; wait "$TIMER" 2>/dev/null || true
timer 10
agents_left() {
    local n
    for n in "${!PIDS[@]}"; do
        if [[ $n == agent-* && -z "${REAPED[$n]:-}" ]]; then echo "${PIDS[$n]}"; fi
    done
}
while [[ -n "$(agents_left)" ]]; do
    # shellcheck disable=SC2046
    reap_one $(agents_left)
    [[ "$GOT_NAME" == timer ]] && { say "agents still running after 10 s: stopping them"; break; }
done

stop_children  # the router, and any straggler
remove_keys
mv "$LOGS" "$OUT/logs"
LOGS=""
DONE=1
say "run directory: $OUT"
echo "$OUT"
