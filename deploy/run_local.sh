#!/usr/bin/env bash
# Train an lcrl agent on this node with the multi-process runtime: one env-server, N actors
# and the learner, talking over iceoryx2 shared memory under a run id of their own.
#
# With no arguments: Sparse-LC-TD3 on the 8-cavity problem (8d), heat objective, two actors.
set -euo pipefail

usage() {
    cat <<'USAGE'
Usage: deploy/run_local.sh [options]

Starts an env-server, the actors and the learner for one run, shows a live progress line,
stops every process on Ctrl-C or when training ends, checks that none is left and that no
shared-memory files remain, and prints where the results are.

Options:
  --problem P     8d, 16d, 32d, north-linac or pendulum            (default 8d)
  --agent A       td3, lc-td3 or sparse-lc-td3                      (default sparse-lc-td3)
  --objective O   heat, trip, multi or pareto (CEBAF); reward (pendulum)   (default heat / reward)
  --steps N       environment steps (transitions) of the run       (default 15000; 20000 pendulum)
  --actors K      number of actor processes                         (default 2)
  --seed S        seed of every random stream                       (default 0)
  --run-dir DIR   the run directory                                 (default runs/<problem>-<agent>-<objective>-s<seed>-<time>)
  --config FILE   TOML overriding defaults (keys as in a run's config.toml)
  --serial        run environment, actor and learner in one process instead (no IPC)
  -h, --help      this text

Environment: CARGO (default cargo), RUST_LOG (default info for the learner, warn otherwise).
Exit status: the learner's (0 on success), 2 for bad options, 130 after Ctrl-C.
USAGE
}

problem=8d agent=sparse-lc-td3 objective="" steps="" actors=2 seed=0 run_dir="" config="" serial=0
need() { [ $# -ge 2 ] || { echo "run_local.sh: $1 needs a value" >&2; usage >&2; exit 2; }; }
while [ $# -gt 0 ]; do
    case "$1" in
        -h|--help) usage; exit 0 ;;
        --problem) need "$@"; problem="$2"; shift 2 ;;
        --agent) need "$@"; agent="$2"; shift 2 ;;
        --objective) need "$@"; objective="$2"; shift 2 ;;
        --steps) need "$@"; steps="$2"; shift 2 ;;
        --actors) need "$@"; actors="$2"; shift 2 ;;
        --seed) need "$@"; seed="$2"; shift 2 ;;
        --run-dir) need "$@"; run_dir="$2"; shift 2 ;;
        --config) need "$@"; config="$2"; shift 2 ;;
        --serial) serial=1; shift ;;
        *) echo "run_local.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
done
case "$actors" in ''|*[!0-9]*|0) echo "run_local.sh: --actors must be a positive integer, got '$actors'" >&2; exit 2 ;; esac

root="$(cd "$(dirname "$0")/.." && pwd)"
"${CARGO:-cargo}" build --release --quiet --manifest-path "$root/Cargo.toml" \
    -p lcrl-learner -p lcrl-actor -p lcrl-env-server
bin="$root/target/release"

# A run id of its own (at most 16 characters: iceoryx2's socket paths are short).
run_id="r$(date +%s | tail -c 7)$$"
run_id="${run_id:0:16}"
if [ -z "$run_dir" ]; then
    run_dir="runs/${problem}-${agent}-${objective:-default}-s${seed}-$(date +%Y%m%d-%H%M%S)"
fi
train_args=(--problem "$problem" --agent "$agent" --seed "$seed" --out "$run_dir")
[ -n "$objective" ] && train_args+=(--objective "$objective")
[ -n "$steps" ] && train_args+=(--steps "$steps")
[ -n "$config" ] && train_args+=(--config "$config")

if [ "$serial" = 1 ]; then
    exec "$bin/learner" train --serial "${train_args[@]}"
fi

mkdir -p "$run_dir"
logs="$run_dir/logs"
mkdir -p "$logs"
pids=()
cleanup() {
    local pid
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    for _ in $(seq 50); do
        local alive=0
        for pid in "${pids[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
        [ $alive = 0 ] && break
        sleep 0.1
    done
    for pid in "${pids[@]}"; do
        if kill -0 "$pid" 2>/dev/null; then
            echo "run_local.sh: process $pid did not stop; killing it" >&2
            kill -KILL "$pid" 2>/dev/null || true
        fi
    done
    wait 2>/dev/null || true
    local left
    left=$(ls /dev/shm 2>/dev/null | grep -c "^lcrl_${run_id}\." || true)
    if [ "$left" != 0 ]; then
        echo "run_local.sh: warning: $left shared-memory files of run $run_id remain in /dev/shm" >&2
    fi
}
interrupted() { echo; echo "run_local.sh: interrupted; stopping run $run_id" >&2; cleanup; exit 130; }
trap interrupted INT TERM

echo "run $run_id: $problem, $agent, ${objective:-default objective}, $actors actors; logs in $logs"
# The env-server serves the reward the learner trains on (pareto agents: the vector).
server_args=(--problem "$problem" --run-id "$run_id")
case "$objective" in
    "") ;;
    pareto) server_args+=(--objective vector) ;;
    *) server_args+=(--objective "$objective") ;;
esac
RUST_LOG="${RUST_LOG:-warn}" "$bin/env-server" serve "${server_args[@]}" > "$logs/env-server.log" 2>&1 &
pids+=($!)
RUST_LOG="${RUST_LOG:-info}" "$bin/learner" train --run-id "$run_id" "${train_args[@]}" \
    > "$logs/learner.log" 2>&1 &
learner=$!
pids+=($learner)
for k in $(seq 0 $((actors - 1))); do
    RUST_LOG="${RUST_LOG:-warn}" "$bin/actor" --run-id "$run_id" --problem "$problem" --actor-id "$k" \
        > "$logs/actor-$k.log" 2>&1 &
    pids+=($!)
done

# Live progress: the latest evaluation row of metrics.csv.
show() {
    local row
    row=$(tail -n 1 "$run_dir/metrics.csv" 2>/dev/null || true)
    case "$row" in
        step*|"") printf '\rwaiting for the first evaluation...' ;;
        *) IFS=, read -r s _r h t e b _se u _ <<<"$row"
           printf '\rstep %s  %s updates/s  heat %s  trip %s  energy %s  in-band %s   ' "$s" "$u" "$h" "$t" "$e" "$b" ;;
    esac
}
while kill -0 "$learner" 2>/dev/null; do
    show
    sleep 1
done
show; echo
status=0
wait "$learner" || status=$?
trap - INT TERM
cleanup
if [ "$status" != 0 ]; then
    echo "run_local.sh: the learner failed (exit $status); see $logs/learner.log" >&2
    tail -n 5 "$logs/learner.log" >&2 || true
    exit "$status"
fi
grep -E "^(8d|16d|32d|north-linac|pendulum) " "$logs/learner.log" | tail -n 1 || true
echo "results: $run_dir"
