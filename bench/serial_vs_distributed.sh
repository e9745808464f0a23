#!/usr/bin/env bash
# Wall time of the same short training run, serial (one process, no IPC) against distributed
# (env-server + one actor + learner over iceoryx2, not lockstep), interleaved, with the ratio
# distributed/serial. Both use the run's defaults, so updates per transition are equal (1).
#
# A second variant pins processes with taskset: the learner (serial: the whole run) alone on
# one core, the env-server and the actor on another.
set -euo pipefail

usage() {
    cat <<'USAGE'
Usage: bench/serial_vs_distributed.sh [options]

Runs `learner train --serial` and the distributed run (env-server serve, actor, learner train
--run-id) alternately, REPS times each, and prints each wall time, the medians and the ratio
distributed/serial. Wall time is from starting the run's first process to the learner's exit.

Options:
  --problem P        problem (default 8d)
  --agent A          td3, lc-td3 or sparse-lc-td3 (default sparse-lc-td3)
  --steps N          environment steps of each run (default 3000)
  --seed S           seed of every run (default 0)
  --reps R           repetitions of each mode per variant (default 3)
  --publish-every K  distributed learner: publish the policy every K updates (default: the
                     learner's own default)
  --pin MODE         auto (pinned variant too when taskset and 2 CPUs exist), yes, no
                     (default auto)
  --keep DIR         keep the run directories under DIR (default: a temporary directory,
                     removed at the end)
  -h, --help         this text

Needs target/release/{learner,actor,env-server}; builds them (cargo build --release) if one
is missing. Exit status: 0 when every run succeeded, 1 when one failed, 2 for bad options.
USAGE
}

problem=8d agent=sparse-lc-td3 steps=3000 seed=0 reps=3 publish_every="" pin=auto keep=""
need() { [ $# -ge 2 ] || { echo "serial_vs_distributed.sh: $1 needs a value" >&2; exit 2; }; }
while [ $# -gt 0 ]; do
    case "$1" in
        -h|--help) usage; exit 0 ;;
        --problem) need "$@"; problem="$2"; shift 2 ;;
        --agent) need "$@"; agent="$2"; shift 2 ;;
        --steps) need "$@"; steps="$2"; shift 2 ;;
        --seed) need "$@"; seed="$2"; shift 2 ;;
        --reps) need "$@"; reps="$2"; shift 2 ;;
        --publish-every) need "$@"; publish_every="$2"; shift 2 ;;
        --pin) need "$@"; pin="$2"; shift 2 ;;
        --keep) need "$@"; keep="$2"; shift 2 ;;
        *) echo "serial_vs_distributed.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
done
case "$reps" in ''|*[!0-9]*|0) echo "serial_vs_distributed.sh: --reps must be a positive integer" >&2; exit 2 ;; esac
case "$pin" in auto|yes|no) ;; *) echo "serial_vs_distributed.sh: --pin is auto, yes or no" >&2; exit 2 ;; esac

root="$(cd "$(dirname "$0")/.." && pwd)"
bin="$root/target/release"
for b in learner actor env-server; do
    if [ ! -x "$bin/$b" ]; then
        "${CARGO:-cargo}" build --release --quiet --manifest-path "$root/Cargo.toml" \
            -p lcrl-learner -p lcrl-actor -p lcrl-env-server
        break
    fi
done

# The first two CPUs this process may run on, for the pinned variant.
cpus=()
allowed=$(awk '/^Cpus_allowed_list/ {print $2}' /proc/self/status)
IFS=, read -ra parts <<<"$allowed"
for part in "${parts[@]}"; do
    lo=${part%-*} hi=${part#*-}
    for ((c = lo; c <= hi; c++)); do cpus+=("$c"); done
done
if [ "$pin" = auto ]; then
    if command -v taskset >/dev/null && [ "${#cpus[@]}" -ge 2 ]; then pin=yes; else pin=no; fi
elif [ "$pin" = yes ] && { ! command -v taskset >/dev/null || [ "${#cpus[@]}" -lt 2 ]; }; then
    echo "serial_vs_distributed.sh: --pin yes needs taskset and two CPUs" >&2
    exit 2
fi

if [ -n "$keep" ]; then
    mkdir -p "$keep"
    work="$(cd "$keep" && pwd)"
else
    work="$(mktemp -d "${TMPDIR:-/tmp}/lcrl-svd.XXXXXX")"
fi

pids=()
stop_all() {
    local pid
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    for _ in $(seq 50); do
        local alive=0
        for pid in "${pids[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
        [ $alive = 0 ] && break
        sleep 0.1
    done
    for pid in "${pids[@]}"; do kill -KILL "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
    pids=()
}
on_exit() {
    stop_all
    [ -z "$keep" ] && rm -rf "$work"
}
trap on_exit EXIT
trap 'echo; echo "serial_vs_distributed.sh: interrupted" >&2; exit 130' INT TERM

now() { date +%s.%N; }
# Sets `children` to the CPU seconds (user + system) of all reaped child processes so far.
# `times` must run in this shell itself: in a subshell it counts that subshell's children.
children=0
children_cpu() {
    times >"$work/.times"
    children=$(tail -n 1 "$work/.times" | awk '{
        total = 0
        for (i = 1; i <= 2; i++) { split($i, p, "m"); sub("s", "", p[2]); total += p[1] * 60 + p[2] }
        printf "%.2f", total }')
}
elapsed() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", b - a }'; }
median() { printf '%s\n' "$@" | sort -g | awk '{ v[NR] = $1 } END { if (NR % 2) print v[(NR + 1) / 2]; else printf "%.2f\n", (v[NR / 2] + v[NR / 2 + 1]) / 2 }'; }

train_args=(--problem "$problem" --agent "$agent" --steps "$steps" --seed "$seed")
# The summary line the learner prints at the end (objective values of the final policy).
summary() { grep -E "^$problem " "$1" | tail -n 1 || true; }

# run_serial NAME PIN: sets `wall` to the wall time and `cpu` to the CPU time of the run's
# processes, in seconds. (Not in a subshell, so the traps see every process started.)
wall="" cpu=""
run_serial() {
    local name=$1 pin_learner=$2 out="$work/$1" t0 t1 c0
    local pre=()
    [ -n "$pin_learner" ] && pre=(taskset -c "$pin_learner")
    children_cpu
    c0=$children
    t0=$(now)
    if ! RUST_LOG=warn "${pre[@]}" "$bin/learner" train --serial "${train_args[@]}" --out "$out" \
        >"$work/$name.log" 2>&1; then
        echo "serial_vs_distributed.sh: serial run $name failed; see $work/$name.log" >&2
        tail -n 5 "$work/$name.log" >&2
        return 1
    fi
    t1=$(now)
    wall=$(elapsed "$t0" "$t1") cpu=""
    children_cpu
    cpu=$(elapsed "$c0" "$children")
}

# run_distributed NAME RUN_ID PIN_LEARNER PIN_OTHERS: sets `wall` and `cpu` as run_serial.
run_distributed() {
    local name=$1 run_id=$2 pin_learner=$3 pin_others=$4 out="$work/$1" t0 t1 c0 status=0
    local pre_l=() pre_o=()
    [ -n "$pin_learner" ] && pre_l=(taskset -c "$pin_learner")
    [ -n "$pin_others" ] && pre_o=(taskset -c "$pin_others")
    local learner_args=(--run-id "$run_id" "${train_args[@]}" --out "$out")
    [ -n "$publish_every" ] && learner_args+=(--publish-every "$publish_every")
    mkdir -p "$out"
    children_cpu
    c0=$children
    t0=$(now)
    RUST_LOG=warn "${pre_o[@]}" "$bin/env-server" serve --problem "$problem" --run-id "$run_id" \
        >"$work/$name-env-server.log" 2>&1 &
    pids+=($!)
    RUST_LOG=warn "${pre_l[@]}" "$bin/learner" train "${learner_args[@]}" \
        >"$work/$name.log" 2>&1 &
    local learner=$!
    pids+=($learner)
    RUST_LOG=warn "${pre_o[@]}" "$bin/actor" --run-id "$run_id" --problem "$problem" --actor-id 0 \
        >"$work/$name-actor.log" 2>&1 &
    pids+=($!)
    wait "$learner" || status=$?
    t1=$(now)
    stop_all
    if [ "$status" != 0 ]; then
        echo "serial_vs_distributed.sh: distributed run $name failed (learner exit $status); see $work/$name.log" >&2
        tail -n 5 "$work/$name.log" >&2
        return 1
    fi
    local left
    left=$(find /dev/shm -maxdepth 1 -name "lcrl_${run_id}.*" 2>/dev/null | wc -l)
    if [ "$left" != 0 ]; then
        echo "serial_vs_distributed.sh: run $run_id left $left shared-memory files" >&2
        return 1
    fi
    wall=$(elapsed "$t0" "$t1") cpu=""
    children_cpu
    cpu=$(elapsed "$c0" "$children")
}

# variant TAG DESCRIPTION PIN_LEARNER PIN_OTHERS
variant() {
    local label=$1 pl=$3 po=$4 r s d sc dc serial=() distributed=() serial_cpu=() distributed_cpu=()
    echo "== $2: $problem, $agent, $steps steps, seed $seed, $reps repetitions, interleaved"
    for r in $(seq "$reps"); do
        # A run id of its own per distributed run (at most 16 characters).
        local run_id="sv$$${label:0:1}$r"
        run_id="${run_id:0:16}"
        # Alternate which mode goes first, so a drift in the machine's load hits both.
        if [ $((r % 2)) = 1 ]; then
            run_serial "$label-serial-$r" "$pl" || exit 1
            s=$wall sc=$cpu
            run_distributed "$label-distributed-$r" "$run_id" "$pl" "$po" || exit 1
            d=$wall dc=$cpu
        else
            run_distributed "$label-distributed-$r" "$run_id" "$pl" "$po" || exit 1
            d=$wall dc=$cpu
            run_serial "$label-serial-$r" "$pl" || exit 1
            s=$wall sc=$cpu
        fi
        serial+=("$s") distributed+=("$d") serial_cpu+=("$sc") distributed_cpu+=("$dc")
        printf '  rep %d: serial %6.2f s (cpu %6.2f s)   distributed %6.2f s (cpu %6.2f s)\n' \
            "$r" "$s" "$sc" "$d" "$dc"
        printf '         serial:      %s\n' "$(summary "$work/$label-serial-$r.log")"
        printf '         distributed: %s\n' "$(summary "$work/$label-distributed-$r.log")"
    done
    local ms md
    ms=$(median "${serial[@]}") md=$(median "${distributed[@]}")
    printf '  median: serial %6.2f s (cpu %6.2f s)   distributed %6.2f s (cpu %6.2f s)   ratio distributed/serial %.3f\n' \
        "$ms" "$(median "${serial_cpu[@]}")" "$md" "$(median "${distributed_cpu[@]}")" \
        "$(awk -v a="$md" -v b="$ms" 'BEGIN { print a / b }')"
}

echo "machine: $(nproc) CPUs ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //')), load average $(cut -d' ' -f1-3 /proc/loadavg)"
variant unpinned "unpinned" "" ""
if [ "$pin" = yes ]; then
    variant pinned "pinned (learner on CPU ${cpus[1]}, env-server + actor on CPU ${cpus[0]}; serial on CPU ${cpus[1]})" \
        "${cpus[1]}" "${cpus[0]}"
fi
echo "load average at the end: $(cut -d' ' -f1-3 /proc/loadavg)"
