#!/usr/bin/env bash
# Fingerprints of short training runs, for checking that a refactoring changes no behaviour:
# for each problem and agent, one serial run and one distributed lockstep run (env-server,
# one actor, learner over iceoryx2), and the SHA-256 of each run's checkpoint.safetensors and
# of its metrics.csv without the updates_per_s column (wall-clock speed, never the same).
#
#   bench/fingerprint.sh > before.txt; (refactor, rebuild); bench/fingerprint.sh > after.txt
#   diff before.txt after.txt     # no output: the same weights and evaluations
#
# Environment: PROBLEMS (default "8d north-linac"), AGENTS (default "td3 lc-td3
# sparse-lc-td3"), STEPS (default 1200), SEED (default 3). Needs target/release binaries.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="$root/target/release"
problems=${PROBLEMS:-"8d north-linac"}
agents=${AGENTS:-"td3 lc-td3 sparse-lc-td3"}
steps=${STEPS:-1200} seed=${SEED:-3}
for b in learner actor env-server; do
    [ -x "$bin/$b" ] || { echo "fingerprint.sh: $bin/$b missing; cargo build --release" >&2; exit 2; }
done
work="$(mktemp -d "${TMPDIR:-/tmp}/lcrl-fp.XXXXXX")"
pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

fingerprint() { # DIR: the two hashes of a finished run
    local dir=$1 w m
    w=$(sha256sum "$dir/checkpoint.safetensors" | cut -c1-16)
    m=$(awk -F, 'NR == 1 { for (i = 1; i <= NF; i++) if ($i == "updates_per_s") u = i }
        { line = ""; for (i = 1; i <= NF; i++) if (i != u) line = line $i ","; print line }' \
        "$dir/metrics.csv" | sha256sum | cut -c1-16)
    echo "weights $w metrics $m"
}

n=0
for problem in $problems; do
    for agent in $agents; do
        args=(--problem "$problem" --agent "$agent" --steps "$steps" --seed "$seed")
        serial="$work/$problem-$agent-serial"
        RUST_LOG=warn "$bin/learner" train --serial "${args[@]}" --out "$serial" \
            >"$serial.log" 2>&1 || { echo "fingerprint.sh: $serial failed" >&2; tail -5 "$serial.log" >&2; exit 1; }
        echo "$problem $agent serial $(fingerprint "$serial")"

        n=$((n + 1))
        run_id="fp$$n"
        run_id=${run_id:0:16}
        dist="$work/$problem-$agent-dist"
        RUST_LOG=warn "$bin/env-server" serve --problem "$problem" --run-id "$run_id" \
            >"$dist-env-server.log" 2>&1 &
        pids+=($!)
        RUST_LOG=warn "$bin/learner" train --run-id "$run_id" --lockstep "${args[@]}" \
            --out "$dist" >"$dist.log" 2>&1 &
        learner=$!
        RUST_LOG=warn "$bin/actor" --run-id "$run_id" --problem "$problem" --actor-id 0 \
            --lockstep >"$dist-actor.log" 2>&1 &
        pids+=($!)
        status=0
        wait "$learner" || status=$?
        for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
        wait 2>/dev/null || true
        pids=()
        [ "$status" = 0 ] || { echo "fingerprint.sh: $dist failed ($status)" >&2; tail -5 "$dist.log" >&2; exit 1; }
        echo "$problem $agent distributed $(fingerprint "$dist")"
    done
done
