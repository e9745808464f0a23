#!/usr/bin/env bash
# Create (or refresh) the virtual environment of the Python env-server (lcrl_env):
#   deploy/python/setup_venv.sh [DIR]        (default DIR: <repo>/target/python-venv)
# Installs requirements.txt with pip, and puts lcrl_env on the venv's path through a .pth file
# naming this directory (PYTHONPATH-style, nothing built or copied), so DIR/bin/python -m
# lcrl_env runs the package from this checkout. Idempotent: when DIR
# already holds exactly these requirements it only checks the imports (well under a second).
# Environment: PYTHON, the interpreter to create the venv with (default python3, >= 3.9).
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
venv="${1:-$root/target/python-venv}"
python="${PYTHON:-python3}"
stamp="$venv/.lcrl-env-stamp"
want="$(cat "$here/requirements.txt" "$here/pyproject.toml" | sha256sum | cut -d' ' -f1) $here"

check() { "$venv/bin/python" -c 'import lcrl_env, iceoryx2, gymnasium, numpy, caproto' 2>/dev/null; }

if [ -x "$venv/bin/python" ] && [ "$(cat "$stamp" 2>/dev/null)" = "$want" ] && check; then
    echo "setup_venv.sh: $venv is up to date"
    exit 0
fi

command -v "$python" >/dev/null || { echo "setup_venv.sh: no $python on PATH (set PYTHON)" >&2; exit 1; }
"$python" -c 'import sys; sys.exit(sys.version_info < (3, 9))' \
    || { echo "setup_venv.sh: $python is older than Python 3.9" >&2; exit 1; }
[ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
pip=("$venv/bin/python" -m pip --disable-pip-version-check --quiet)
"${pip[@]}" install -r "$here/requirements.txt"
site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
echo "$here" > "$site/lcrl_env.pth"
check || { echo "setup_venv.sh: lcrl_env does not import in $venv" >&2; exit 1; }
echo "$want" > "$stamp"
echo "setup_venv.sh: $venv ready ($("$venv/bin/python" --version), $("$venv/bin/python" -c 'import gymnasium; print("gymnasium", gymnasium.__version__)'))"
