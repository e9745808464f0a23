#!/usr/bin/env bash
# The protected-machine grid: Sparse-LC-TD3 heat, 50,000 transitions, trained through
# deploy/run_local.sh (env-server, 2 actors, learner) once per (mode, problem, seed), with the
# committed heat sweep's configuration. A finished cell (its summary.json present) is skipped,
# so a stopped grid resumes where it was.
#
#   bench/protected_grid.sh MODE OUT [PROBLEM...]
#
# Every cell trains with `td3.state_input = false` (STATE_INPUT=true keeps the sweep's
# `true`): on a protected machine every episode starts where the machine stands, in band,
# so a policy that reads the start state learns it only there, and the evaluation's starts,
# drawn over the whole unit ball, find it untrained (8d seed 1 with the state read: 81 % of
# the evaluation in band at step 50,000). The CEBAF reward does not depend on the start
# state, so the policy loses nothing by ignoring it.
#
# Every cell also fits the energy equation by STLSQ on the replay buffer
# (`constraint.library_fit = "stlsq"`; LIBRARY_FIT=gradient-descent keeps the sweep's). Under
# the interlock the warm-up walks the machine around its setting, and gradient descent on
# that narrow spread had not found the equation by the end of the warm-up on 32d (surrogate
# MSE 0.23 MeV²): the filter then trusted a wrong band, every move tripped at its first step,
# and nothing more was learned (10,000 transitions, 9,252 trips). STLSQ solves the least
# squares on the whole buffer and has the exact equation by its first refit.
#
# And td3.actor_lr = 1e-3 (ACTOR_LR overrides it; ACTOR_LR=0.0003 is the sweep's): without
# the state input the policy is one vector that the actor's Adam moves by about its learning
# rate per step (docs/tuning.md), and 3e-4 left 8d at 2.1 % and 32d at 5.5 % after 50,000
# transitions, 1e-3 at 1.2 % and 2.1 %.
#
# MODE: unprotected | protected (--max-step-change 0.1 --energy-interlock, the safety filter
# and the ramps' settings as transitions on: the defaults) | no-filter (the same protection,
# --no-safety-filter) | targets-only (the same protection, --no-ramp-transitions: one
# transition per target, however many ramp steps it took). SEEDS (default "1 2 3") and STEPS
# (default 50000) come from the environment; the binaries are run_local.sh's (CARGO_TARGET_DIR,
# --no-build when NO_BUILD=1). RUN_LOCAL names the script (default deploy/run_local.sh; give a
# copy while editing the checkout: bash reads a script as it runs it). Each cell keeps its
# small files under OUT/MODE/PROBLEM/seed-S/.
set -euo pipefail
mode=${1:?usage: bench/protected_grid.sh MODE OUT [PROBLEM...]}
out=${2:?usage: bench/protected_grid.sh MODE OUT [PROBLEM...]}
shift 2
problems=("$@")
[ ${#problems[@]} -gt 0 ] || problems=(8d 32d)
case "$mode" in
    unprotected) protection=() ;;
    protected) protection=(--max-step-change 0.1 --energy-interlock) ;;
    no-filter) protection=(--max-step-change 0.1 --energy-interlock --no-safety-filter) ;;
    targets-only) protection=(--max-step-change 0.1 --energy-interlock --no-ramp-transitions) ;;
    *) echo "bench/protected_grid.sh: MODE must be unprotected, protected, no-filter or targets-only, not $mode" >&2; exit 2 ;;
esac
# The checkout (configs, run_local.sh); LCRL_REPO for a copy of this script run elsewhere.
here=${LCRL_REPO:-$(cd "$(dirname "$0")/.." && pwd)}
build=()
[ "${NO_BUILD:-0}" = 1 ] && build=(--no-build)
for problem in "${problems[@]}"; do
    for seed in ${SEEDS:-1 2 3}; do
        cell="$out/$mode/$problem/seed-$seed"
        [ -f "$cell/summary.json" ] && continue
        sweep_config="$here/results/heat/$problem/heat/sparse-lc-td3/trial-0/config.toml"
        config=$(mktemp "${TMPDIR:-/tmp}/lcrl-grid-config-XXXXXX.toml")
        edits=()
        [ "${STATE_INPUT:-false}" = true ] || edits+=(-e 's/^\[td3\]$/[td3]\nstate_input = false/')
        fit=${LIBRARY_FIT:-stlsq}
        edits+=(-e "s/^library_fit = .*/library_fit = \"$fit\"/")
        edits+=(-e "s/^actor_lr = .*/actor_lr = ${ACTOR_LR:-0.001}/")
        sed "${edits[@]}" "$sweep_config" > "$config"
        run_dir=$(mktemp -d "${TMPDIR:-/tmp}/lcrl-grid-XXXXXX")
        rmdir "$run_dir"
        "${RUN_LOCAL:-$here/deploy/run_local.sh}" "${build[@]}" --config "$config" --problem "$problem" \
            --seed "$seed" --steps "${STEPS:-50000}" --checkpoint-every 0 \
            --run-dir "$run_dir" "${protection[@]}" > "$run_dir.log" 2>&1 || {
            echo "$mode $problem seed $seed failed: see $run_dir.log" >&2
            continue
        }
        mkdir -p "$cell"
        for f in summary.json config.toml metrics.csv env-server.json; do
            [ -f "$run_dir/$f" ] && cp "$run_dir/$f" "$cell/"
        done
        tail -n 40 "$run_dir.log" > "$cell/run_local.log"
        # Each actor's last status line (its interlock trips, after the warm-up too, at
        # RUST_LOG=info).
        for log in "$run_dir"/logs/actor-*.log; do
            grep "steps/s" "$log" | tail -n 1
        done > "$cell/actors.log" || true
        rm -rf "$run_dir" "$run_dir.log" "$config"
        echo "$mode $problem seed $seed done"
    done
done
