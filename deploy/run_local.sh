#!/usr/bin/env bash
# Train an lcrl agent on this node with the multi-process runtime: one env-server, N actors
# and the learner, talking over iceoryx2 shared memory under a run id of their own.
#
# With no arguments: Sparse-LC-TD3 on the 8-cavity problem (8d), heat objective, two actors.
# With --policy RUN_DIR: that run's trained policy against the simulator's env-server, no
# learner (docs/deploy.md).
set -euo pipefail
# A run's directory, logs and checkpoints are its user's alone (the binaries restrict what
# they create themselves; this covers what the script creates: the run directory, logs/).
umask 077

usage() {
    cat <<'USAGE'
Usage: deploy/run_local.sh [options]
       deploy/run_local.sh --policy RUN_DIR [--episodes N] [--preference U] [--log FILE]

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
  --config FILE   TOML overriding the defaults, with the keys of a run's config.toml (any
                  subset, e.g. deploy/configs/quick-8d.toml); the flags above win over it
  --checkpoint-every M
                  write a resumable checkpoint (RUN_DIR/state.bin) every M learner updates;
                  0 turns it off                                    (default 1000)
  --resume DIR    continue the run in DIR from its last checkpoint (after a crash, a kill
                  or Ctrl-C): its problem, agent, objective, seed, table and options are
                  DIR's own (--problem, --agent, --objective, --seed, --run-dir or --config
                  with it is refused); --steps N extends it, --checkpoint-every M changes
                  the interval. A finished run resumed without new --steps says so and exits 0.
  --serial        run environment, actor and learner in one process instead (no IPC, no
                  env-server or actor processes, no check for leftovers): the learner's own
                  progress bar on a terminal, one log line per evaluation otherwise
  --evaluate-on W model or env-server: where the learner scores its evaluations (default
                  model; env-server, as a real machine needs, costs machine time: see
                  learner train --help). Refused with --serial
  --env-cmd CMD   start CMD as the env-server instead of `env-server serve`, run as
                  bash -c "exec CMD --run-id RUN_ID" with LCRL_RUN_ID exported; e.g.
                  --env-cmd "target/python-venv/bin/python -m lcrl_env Pendulum-v1"
                  (docs/python-env-server.md). It must serve --problem.
  --policy DIR    run the trained policy of run directory DIR (its checkpoint.safetensors)
                  against the simulator's env-server instead of training: one frozen-policy
                  actor (actor --policy), no learner, no exploration noise. The problem,
                  objective and table are DIR's (--problem, --agent, --objective, --seed,
                  --steps, --config or --resume with it is refused; --env-cmd serves it
                  another way). DIR is left as it is: the deployment's logs and its log
                  of every setting applied and what the server returned (deploy.csv) go to
                  a directory of its own, --run-dir or runs/deploy-<DIR's name>-<time>
  --episodes N    with --policy: episodes to run (a CEBAF episode is one setting) (default 1)
  --preference U  with --policy, for a Pareto policy: preference weights (U, 1 - U)
  --log FILE      with --policy: the CSV log instead of the deployment directory's deploy.csv
  --max-step-change X, --max-change-per-s R, --energy-interlock[=M]
                  machine protection, passed to the env-server (the simulator's, or
                  --env-cmd's): no move of any cavity by more than X per step, or faster
                  than R per second, and an interlock trip (the last safe setting restored)
                  when the energy leaves its band by more than M (default 0). Training and
                  --policy then move the machine in ramps inside the limits, every episode
                  starting where the machine stands (docs/protected-machine.md)
  --no-safety-filter
                  under --energy-interlock, training actors send their targets as drawn.
                  By default each is first projected onto the band the agent's own model of
                  the energy predicts (LC-TD3 and Sparse-LC-TD3; TD3 has no model)
  --no-ramp-transitions
                  under --max-step-change, training actors hand over only each target's
                  transition. By default every setting a ramp applies is a transition of
                  its own (each counts in --steps): one machine step per transition
  --no-build      do not run cargo: use the binaries in target/release as they are (an
                  error if one is missing). Without it the script builds only when a binary
                  is missing or older than the Rust sources or Cargo.lock
  -h, --help      this text

A short run that converges (5000 steps; about 20 s of training on 2 cores):
  deploy/run_local.sh --config deploy/configs/quick-8d.toml
and, had it been stopped, its continuation:
  deploy/run_local.sh --resume runs/<its run directory>

Progress, after each evaluation (every eval.every steps): step, learner updates per second,
mean heat (W), trip rate (/h) and energy gain (MeV) of the deterministic policy over the
evaluation configurations, and the share of them inside the energy band (Pendulum: the
return). Logs of every process are in RUN_DIR/logs/.

Environment: CARGO (default cargo; the build step runs "$CARGO build --release"),
CARGO_TARGET_DIR (default target/; the binaries are taken from its release/),
RUST_LOG (default info for the learner, warn otherwise).
Exit status: 0 when training ended and nothing of the run was left; the learner's status
when it failed (with --policy: the frozen-policy actor's status, and 5 when the env-server
refused some of its settings); 1 when the build failed or --no-build found no binaries; 2
for bad options; 3 when training ended but a
process or shared-memory file of the run was left; 4 when every actor failed (killed, say)
while the learner still waited for transitions (the message names them); 130 after Ctrl-C
(143 after SIGTERM).
USAGE
}

problem=8d agent=sparse-lc-td3 objective="" steps="" actors=2 seed=0 run_dir="" config="" serial=0
env_cmd="" evaluate_on="" checkpoint_every="" resume="" fixed=() policy="" episodes="" preference=""
policy_log="" no_build=0 protection=() actor_extra=()
need() { [ $# -ge 2 ] || { echo "run_local.sh: $1 needs a value" >&2; usage >&2; exit 2; }; }
while [ $# -gt 0 ]; do
    case "$1" in
        -h|--help) usage; exit 0 ;;
        --problem) need "$@"; problem="$2"; fixed+=("$1"); shift 2 ;;
        --agent) need "$@"; agent="$2"; fixed+=("$1"); shift 2 ;;
        --objective) need "$@"; objective="$2"; fixed+=("$1"); shift 2 ;;
        --steps) need "$@"; steps="$2"; fixed+=(--steps); shift 2 ;;
        --actors) need "$@"; actors="$2"; shift 2 ;;
        --seed) need "$@"; seed="$2"; fixed+=("$1"); shift 2 ;;
        --run-dir) need "$@"; run_dir="$2"; fixed+=("$1"); shift 2 ;;
        --config) need "$@"; config="$2"; fixed+=("$1"); shift 2 ;;
        --checkpoint-every) need "$@"; checkpoint_every="$2"; shift 2 ;;
        --resume) need "$@"; resume="$2"; shift 2 ;;
        --serial) serial=1; shift ;;
        --env-cmd) need "$@"; env_cmd="$2"; shift 2 ;;
        --evaluate-on) need "$@"; evaluate_on="$2"; shift 2 ;;
        --policy) need "$@"; policy="$2"; shift 2 ;;
        --episodes) need "$@"; episodes="$2"; shift 2 ;;
        --preference) need "$@"; preference="$2"; shift 2 ;;
        --log) need "$@"; policy_log="$2"; shift 2 ;;
        --no-build) no_build=1; shift ;;
        --max-step-change|--max-change-per-s) need "$@"; protection+=("$1" "$2"); shift 2 ;;
        --energy-interlock) protection+=(--energy-interlock); shift ;;
        --energy-interlock=*) protection+=(--energy-interlock "${1#*=}"); shift ;;
        --no-safety-filter|--no-ramp-transitions) actor_extra+=("$1"); shift ;;
        *) echo "run_local.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
done
case "$actors" in ''|*[!0-9]*) echo "run_local.sh: --actors must be a positive integer, got '$actors'" >&2; exit 2 ;; esac
# Decimal, whatever its leading zeros (bash reads 08 as a bad octal number, 010 as 8).
actors=$((10#$actors))
[ "$actors" -ge 1 ] || { echo "run_local.sh: --actors must be a positive integer, got 0" >&2; exit 2; }
case "$steps" in *[!0-9]*|0) echo "run_local.sh: --steps must be a positive integer, got '$steps'" >&2; exit 2 ;; esac
case "$seed" in ''|*[!0-9]*) echo "run_local.sh: --seed must be a non-negative integer, got '$seed'" >&2; exit 2 ;; esac
case "$checkpoint_every" in *[!0-9]*) echo "run_local.sh: --checkpoint-every must be a non-negative integer, got '$checkpoint_every'" >&2; exit 2 ;; esac
if [ -z "$policy" ] && { [ -n "$episodes" ] || [ -n "$preference" ] || [ -n "$policy_log" ]; }; then
    echo "run_local.sh: --episodes, --preference and --log go with --policy" >&2
    exit 2
fi
if [ ${#actor_extra[@]} != 0 ] && { [ -n "$policy" ] || [ "$serial" = 1 ]; }; then
    echo "run_local.sh: ${actor_extra[*]} is for training actors; --policy and --serial run none" >&2
    exit 2
fi
if [ -n "$policy" ]; then
    # --run-dir names the deployment's own directory; the others are the trained run's.
    blocking=()
    for f in ${fixed[@]+"${fixed[@]}"}; do [ "$f" = --run-dir ] || blocking+=("$f"); done
    if [ ${#blocking[@]} != 0 ] || [ -n "$resume" ] || [ "$serial" = 1 ]; then
        echo "run_local.sh: --policy $policy runs that run's policy on its own problem and table; drop ${blocking[*]}${resume:+ --resume}$([ "$serial" = 1 ] && echo ' --serial')" >&2
        exit 2
    fi
    if [ ! -r "$policy/checkpoint.safetensors" ] || [ ! -r "$policy/config.toml" ]; then
        echo "run_local.sh: --policy $policy: no trained run there (config.toml and checkpoint.safetensors)" >&2
        exit 2
    fi
    case "$episodes" in *[!0-9]*|0) echo "run_local.sh: --episodes must be a positive integer, got '$episodes'" >&2; exit 2 ;; esac
fi
# --steps extends a resumed run: not a setting --resume refuses.
fixed_for_resume=()
for f in ${fixed[@]+"${fixed[@]}"}; do [ "$f" != --steps ] && fixed_for_resume+=("$f"); done
if [ -n "$resume" ]; then
    if [ ${#fixed_for_resume[@]} != 0 ]; then
        echo "run_local.sh: --resume continues the run in $resume with its own settings; drop ${fixed_for_resume[*]}" >&2
        exit 2
    fi
    if [ ! -r "$resume/config.toml" ] || [ ! -r "$resume/state.bin" ]; then
        echo "run_local.sh: --resume $resume: no run with a checkpoint there (config.toml and state.bin)" >&2
        exit 2
    fi
    # The env-server and the actors serve the run's own problem, objective and table.
    key() { sed -n "s/^$1 = \"\(.*\)\"\$/\1/p" "$resume/config.toml" | head -n 1; }
    problem=$(key problem) agent=$(key agent) objective=$(key objective) table=$(key table)
    # Pendulum's only objective is the env-server's default.
    [ "$objective" = reward ] && objective=""
    seed=$(sed -n 's/^seed = \([0-9]*\)$/\1/p' "$resume/config.toml" | head -n 1)
    run_dir=$resume
fi
if [ -n "$policy" ]; then
    # The simulator of the run that trained the policy: its problem, objective and table.
    key() { sed -n "s/^$1 = \"\(.*\)\"\$/\1/p" "$policy/config.toml" | head -n 1; }
    problem=$(key problem) agent=$(key agent) objective=$(key objective) table=$(key table)
    [ "$objective" = reward ] && objective=""
    # The trained run stays as it is: the deployment writes a directory of its own.
    [ -n "$run_dir" ] || run_dir="runs/deploy-$(basename "$policy")-$(date +%Y%m%d-%H%M%S)"
    [ -n "$policy_log" ] || policy_log="$run_dir/deploy.csv"
fi
if [ -n "$config" ] && [ ! -r "$config" ]; then
    echo "run_local.sh: --config $config: no such readable file" >&2
    exit 2
fi

root="$(cd "$(dirname "$0")/.." && pwd)"
bin="${CARGO_TARGET_DIR:-$root/target}/release"
# Whether a binary is missing or older than a Rust source or manifest of any workspace
# member (the list read from the workspace's Cargo.toml, so that a new crate is covered), or
# than Cargo.lock: cargo itself takes seconds to say so, or minutes to rebuild on a shared
# machine. A manifest whose members cannot be read counts as stale: cargo then decides.
stale() {
    local b newer crates=()
    mapfile -t crates < <(sed -n '/^members[[:space:]]*=/,/]/p' "$root/Cargo.toml" \
        | grep -o '"[^"]*"' | tr -d '"')
    [ ${#crates[@]} -gt 0 ] || return 0
    for b in learner actor env-server; do
        [ -x "$bin/$b" ] || return 0
        newer=$(find "$root/Cargo.toml" "$root/Cargo.lock" "${crates[@]/#/$root/}" \
            -newer "$bin/$b" \( -name '*.rs' -o -name Cargo.toml -o -name Cargo.lock \) -print -quit 2>/dev/null)
        [ -n "$newer" ] && return 0
    done
    return 1
}
if [ "$no_build" = 1 ]; then
    for b in learner actor env-server; do
        if [ ! -x "$bin/$b" ]; then
            echo "run_local.sh: --no-build: $bin/$b is missing; build with cargo build --release --workspace" >&2
            exit 1
        fi
    done
elif stale; then
    echo "run_local.sh: building the learner, actor and env-server in release mode (a first build takes about 6 minutes on 2 cores; later ones rebuild what changed)" >&2
    if ! "${CARGO:-cargo}" build --release --manifest-path "$root/Cargo.toml" \
        -p lcrl-learner -p lcrl-actor -p lcrl-env-server; then
        echo "run_local.sh: the build failed" >&2
        exit 1
    fi
fi

# A run id of its own (at most 16 characters: iceoryx2's socket paths are short).
run_id="r$(date +%s | tail -c 7)$$"
run_id="${run_id:0:16}"
# The objective the learner resolves when none is given: the run is named by it.
named=$objective
if [ -z "$named" ]; then
    if [ "$problem" = pendulum ]; then named=reward; else named=heat; fi
fi
if [ -z "$run_dir" ]; then
    run_dir="runs/${problem}-${agent}-${named}-s${seed}-$(date +%Y%m%d-%H%M%S)"
fi
if [ -n "$resume" ]; then
    # Everything else comes from the checkpoint, --checkpoint-every included unless given.
    train_args=(--resume "$resume")
else
    train_args=(--problem "$problem" --agent "$agent" --seed "$seed" --out "$run_dir")
    [ -n "$objective" ] && train_args+=(--objective "$objective")
    [ -n "$config" ] && train_args+=(--config "$config")
    # On by default, so that a run stopped or killed can be resumed.
    train_args+=(--checkpoint-every "${checkpoint_every:-1000}")
fi
[ -n "$resume" ] && [ -n "$checkpoint_every" ] && train_args+=(--checkpoint-every "$checkpoint_every")
[ -n "$steps" ] && train_args+=(--steps "$steps")
[ -n "$evaluate_on" ] && train_args+=(--evaluate-on "$evaluate_on")

if [ "$serial" = 1 ]; then
    exec "$bin/learner" train --serial "${train_args[@]}"
fi

mkdir -p "$run_dir"
logs="$run_dir/logs"
mkdir -p "$logs"
# Appended to, so that a resumed run keeps the logs of the one it continues.
pids=()
# The processes in the order they are started below: env-server, learner, actors.
name_of() {
    case "$1" in
        0) echo env-server ;;
        1) if [ -n "$policy" ]; then echo actor-policy; else echo learner; fi ;;
        *) echo "actor-$(($1 - 2))" ;;
    esac
}
# The last lines of a process's log, indented, on stderr.
log_tail() { tail -n "${2:-10}" "$logs/$(name_of "$1").log" 2>/dev/null | sed 's/^/    /' >&2 || true; }
# Stop every process of the run (SIGTERM; SIGKILL after 5 s), then check that none is left
# and that the run left no file in /dev/shm or under its iceoryx2 root (the run's last
# process removes them when it exits cleanly). Returns 1 if anything is left.
cleanup() {
    local i pid alive left=0 files
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    for _ in $(seq 50); do
        alive=0
        for pid in "${pids[@]}"; do
            if kill -0 "$pid" 2>/dev/null; then alive=1; fi
        done
        if [ $alive = 0 ]; then break; fi
        sleep 0.1
    done
    for i in "${!pids[@]}"; do
        if kill -0 "${pids[$i]}" 2>/dev/null; then
            echo "run_local.sh: $(name_of "$i") (pid ${pids[$i]}) did not stop within 5 s; killing it" >&2
            kill -KILL "${pids[$i]}" 2>/dev/null || true
        fi
    done
    wait 2>/dev/null || true
    for i in "${!pids[@]}"; do
        if kill -0 "${pids[$i]}" 2>/dev/null; then
            echo "run_local.sh: $(name_of "$i") (pid ${pids[$i]}) is still running" >&2
            left=1
        fi
    done
    files=$({ ls -d "/dev/shm/lcrl_${run_id}."* 2>/dev/null || true
              find "/tmp/iceoryx2/lcrl_${run_id}" ! -type d 2>/dev/null || true; } | wc -l)
    if [ "$files" != 0 ]; then
        echo "run_local.sh: $files files of run $run_id are left in /dev/shm/lcrl_${run_id}.* or /tmp/iceoryx2/lcrl_${run_id}/" >&2
        left=1
    fi
    if [ $left = 0 ]; then
        echo "run $run_id: all ${#pids[@]} processes stopped; no process and no shared-memory file left"
    fi
    return $left
}
stopped() {
    trap - INT TERM HUP
    # Stop the processes even if a message cannot be written (a closed terminal).
    set +e
    echo
    echo "run_local.sh: $1; stopping run $run_id" >&2
    cleanup || true
    echo "partial results and logs: $run_dir" >&2
    exit "$2"
}
trap 'stopped interrupted 130' INT
trap 'stopped terminated 143' TERM
trap 'stopped "hung up" 129' HUP

# The env-server serves the reward the learner trains on (pareto agents: the vector).
server_args=(--problem "$problem" --run-id "$run_id")
[ -n "${table:-}" ] && server_args+=(--table "$table")
case "$objective" in
    "") ;;
    pareto) server_args+=(--objective vector) ;;
    *) server_args+=(--objective "$objective") ;;
esac
# The simulator's record of what it applied and refused, written when it stops.
server_args+=(--stats-file "$run_dir/env-server.json" ${protection[@]+"${protection[@]}"})
# The run's env-server (the simulator, or --env-cmd's), in the background; its PID joins pids.
start_env_server() {
    if [ -n "$env_cmd" ]; then
        # exec: the PID cleanup signals is the user's server itself, not a shell around it.
        LCRL_RUN_ID="$run_id" RUST_LOG="${RUST_LOG:-warn}" \
            bash -c "exec $env_cmd --run-id $run_id ${protection[*]+${protection[*]}}" \
            >> "$logs/env-server.log" 2>&1 &
    else
        RUST_LOG="${RUST_LOG:-warn}" "$bin/env-server" serve "${server_args[@]}" >> "$logs/env-server.log" 2>&1 &
    fi
    pids+=($!)
}
if [ -n "$policy" ]; then
    echo "run $run_id: the trained policy of $policy ($problem, $agent, $named) against the simulator, no learner; logs in $logs"
    set -m
    start_env_server
    actor_args=(--policy "$policy" --run-id "$run_id" --problem "$problem")
    [ -n "$episodes" ] && actor_args+=(--episodes "$episodes")
    [ -n "$preference" ] && actor_args+=(--preference "$preference")
    [ -n "$policy_log" ] && actor_args+=(--log "$policy_log")
    # Its episode lines and summary on the terminal, and in its log.
    RUST_LOG="${RUST_LOG:-warn}" "$bin/actor" "${actor_args[@]}" \
        > >(tee -a "$logs/actor-policy.log") 2>&1 &
    pids+=($!)
    set +m
    status=0
    wait "${pids[1]}" || status=$?
    trap - INT TERM HUP
    clean=0
    cleanup || clean=1
    case "$status" in
        0) ;;
        3) echo "run_local.sh: the env-server refused some of the policy's settings (each is in the log, with its reason)" >&2
           exit 5 ;;
        *) echo "run_local.sh: the frozen-policy actor failed with status $status; the end of $logs/actor-policy.log:" >&2
           log_tail 1 10
           exit "$status" ;;
    esac
    if [ $clean != 0 ]; then exit 3; fi
    exit 0
fi

plural=s
[ "$actors" = 1 ] && plural=""
echo "run $run_id: $problem, $agent, $named, $actors actor$plural; logs in $logs"
# Each process in a process group of its own (job control on while they start): a
# terminal's Ctrl-C then reaches this script only, which stops each process with one
# SIGTERM. Had they got the SIGINT too, that SIGTERM would be their second signal, on which
# an lcrl process exits at once, without removing its shared memory.
set -m
start_env_server
RUST_LOG="${RUST_LOG:-info}" "$bin/learner" train --run-id "$run_id" "${train_args[@]}" \
    >> "$logs/learner.log" 2>&1 &
learner=$!
pids+=($learner)
for k in $(seq 0 $((actors - 1))); do
    RUST_LOG="${RUST_LOG:-warn}" "$bin/actor" --run-id "$run_id" --problem "$problem" --actor-id "$k" \
        ${actor_extra[@]+"${actor_extra[@]}"} >> "$logs/actor-$k.log" 2>&1 &
    pids+=($!)
done
set +m

# Live progress: the latest evaluation row of metrics.csv
# (step,reward,heat,trip,energy,in_band,surrogate_error,updates_per_s,nh).
progress() {
    local row
    row=$(tail -n 1 "$run_dir/metrics.csv" 2>/dev/null || true)
    case "$row" in
        step*|"") echo "waiting for the first evaluation..." ;;
        *) awk -F, -v total="$steps" '{
               step = (total == "") ? $1 : $1 "/" total
               if ($3 == "" || tolower($3) == "nan")   # Pendulum: no heat, trip or energy
                   printf "step %s  %.0f updates/s  return %.1f  in-band %.0f%%", step, $8, $2, 100 * $6
               else
                   printf "step %s  %.0f updates/s  heat %.3f W  trip %.4f /h  energy %.3f MeV  in-band %.0f%%",
                       step, $8, $3, $4, $5, 100 * $6
           }' <<<"$row" ;;
    esac
}
# On a terminal the line is rewritten in place; otherwise each new line is printed once.
show() {
    if [ -t 1 ]; then printf '\r%s   ' "$1"; else echo "$1"; fi
}
last="" reported=() failed_actors=()
while kill -0 "$learner" 2>/dev/null; do
    line=$(progress)
    if [ "$line" != "$last" ]; then show "$line"; last=$line; fi
    # Another process that ended with an error: say which, once, with its log. Training goes
    # on (a killed actor is a fault the run survives); the learner decides the outcome.
    for i in "${!pids[@]}"; do
        [ "$i" = 1 ] && continue
        [[ " ${reported[*]} " == *" $i "* ]] && continue
        kill -0 "${pids[$i]}" 2>/dev/null && continue
        code=0
        wait "${pids[$i]}" || code=$?
        if [ "$code" != 0 ]; then
            [ -t 1 ] && echo
            echo "run_local.sh: $(name_of "$i") (pid ${pids[$i]}) exited with status $code; the end of $logs/$(name_of "$i").log:" >&2
            log_tail "$i" 5
            if [ "$i" -ge 2 ]; then
                failed_actors+=("$(name_of "$i") (pid ${pids[$i]}, status $code)")
            fi
        fi
        reported+=("$i")
    done
    # Every actor failed: nothing will reach the learner again, which would wait for
    # transitions forever. (Actors that exit 0 do so at the end of training.)
    if [ "${#failed_actors[@]}" = "$actors" ]; then
        [ -t 1 ] && echo
        trap - INT TERM HUP
        joined=$(printf '%s; ' "${failed_actors[@]}")
        echo "run_local.sh: every actor of run $run_id has failed: ${joined%; }; the learner has no one to train on; stopping the run" >&2
        cleanup || true
        echo "partial results and logs: $run_dir" >&2
        exit 4
    fi
    sleep 0.5
done
line=$(progress)
if [ "$line" != "$last" ]; then show "$line"; fi
[ -t 1 ] && echo
status=0
wait "$learner" || status=$?
trap - INT TERM HUP
clean=0
cleanup || clean=1
if [ "$status" != 0 ]; then
    echo "run_local.sh: the learner (pid $learner) failed with status $status; the end of $logs/learner.log:" >&2
    log_tail 1 20
    exit "$status"
fi
grep -E "^(8d|16d|32d|north-linac|pendulum) " "$logs/learner.log" | tail -n 1 || true
echo "results: $(cd "$run_dir" && pwd)"
if [ $clean != 0 ]; then exit 3; fi
