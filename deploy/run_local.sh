#!/usr/bin/env bash
# Train an lcrl agent on this node.
#
# With no arguments: Sparse-LC-TD3 on the 8-cavity problem (8d), heat objective.
# This version runs environment, actor and learner in one process (`learner train --serial`);
# the multi-process runtime (env-server, actors and learner over iceoryx2) replaces it.
set -euo pipefail

usage() {
    cat <<'USAGE'
Usage: deploy/run_local.sh [options]

Trains an agent and prints where the results are. With no options: sparse-lc-td3 on 8d,
objective heat, 15000 steps, seed 0.

Options:
  --problem P     8d, 16d, 32d, north-linac or pendulum            (default 8d)
  --agent A       td3, lc-td3 or sparse-lc-td3                      (default sparse-lc-td3)
  --objective O   heat, trip or multi (CEBAF); reward (pendulum)    (default heat / reward)
  --steps N       environment steps                                 (default 15000; 20000 pendulum)
  --seed S        seed of every random stream                       (default 0)
  --run-dir DIR   where the run directory goes                      (default runs/<name>)
  --config FILE   TOML file overriding defaults (keys as in a run's config.toml)
  -h, --help      this text

Environment: CARGO (default cargo), RUST_LOG (default info).
USAGE
}

args=()
run_dir=""
while [ $# -gt 0 ]; do
    case "$1" in
        -h|--help) usage; exit 0 ;;
        --problem|--agent|--objective|--steps|--seed|--config)
            [ $# -ge 2 ] || { echo "run_local.sh: $1 needs a value" >&2; usage >&2; exit 2; }
            args+=("$1" "$2"); shift 2 ;;
        --run-dir)
            [ $# -ge 2 ] || { echo "run_local.sh: $1 needs a value" >&2; exit 2; }
            run_dir="$2"; shift 2 ;;
        *) echo "run_local.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
done

root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
"${CARGO:-cargo}" build --release --quiet -p lcrl-learner
if [ -n "$run_dir" ]; then args+=(--out "$run_dir"); fi
exec "$root/target/release/learner" train --serial "${args[@]}"
