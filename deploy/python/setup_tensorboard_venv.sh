#!/usr/bin/env bash
# Create (or refresh) a virtual environment with TensorBoard (requirements-tensorboard.txt):
#   deploy/python/setup_tensorboard_venv.sh [DIR]    (default DIR: <repo>/target/tensorboard-venv)
# then view runs with DIR/bin/tensorboard --logdir runs/. Idempotent: when DIR already holds
# exactly these requirements it only checks the import.
# Environment: PYTHON, the interpreter to create the venv with (default python3, >= 3.9).
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
venv="${1:-$root/target/tensorboard-venv}"
python="${PYTHON:-python3}"
requirements="$here/requirements-tensorboard.txt"
stamp="$venv/.lcrl-tensorboard-stamp"
want="$(sha256sum "$requirements" | cut -d' ' -f1)"

check() { "$venv/bin/python" -c 'import tensorboard.backend.event_processing.event_accumulator' 2>/dev/null; }

if [ -x "$venv/bin/python" ] && [ "$(cat "$stamp" 2>/dev/null)" = "$want" ] && check; then
    echo "setup_tensorboard_venv.sh: $venv is up to date"
    exit 0
fi

command -v "$python" >/dev/null || { echo "setup_tensorboard_venv.sh: no $python on PATH (set PYTHON)" >&2; exit 1; }
"$python" -c 'import sys; sys.exit(sys.version_info < (3, 9))' \
    || { echo "setup_tensorboard_venv.sh: $python is older than Python 3.9" >&2; exit 1; }
[ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
"$venv/bin/python" -m pip --disable-pip-version-check --quiet install -r "$requirements"
check || { echo "setup_tensorboard_venv.sh: tensorboard does not import in $venv" >&2; exit 1; }
echo "$want" > "$stamp"
echo "setup_tensorboard_venv.sh: $venv ready ($("$venv/bin/python" --version), tensorboard $("$venv/bin/python" -c 'import tensorboard; print(tensorboard.__version__)'))"
