#!/usr/bin/env bash
# Build the lcrl_gym wheel and install it into a virtual environment with its test tools:
#   deploy/python/lcrl_gym/setup_venv.sh [DIR]      (default DIR: <repo>/target/gym-venv)
# Installs requirements.txt (maturin, gymnasium, numpy at exact versions) with pip when DIR
# does not hold them yet, then builds the wheel with maturin into <repo>/target/gym-wheels,
# sharing cargo's target directory with the workspace so compiled crates are reused, and
# installs it unless that very wheel is installed already. Idempotent and quick when nothing
# changed (cargo finds the extension fresh).
# Environment: PYTHON, the interpreter to create the venv with (default python3, >= 3.9).
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
venv="${1:-$root/target/gym-venv}"
python="${PYTHON:-python3}"
wheels="$root/target/gym-wheels"
req_stamp="$venv/.lcrl-gym-requirements"
wheel_stamp="$venv/.lcrl-gym-wheel"
want="$(sha256sum "$here/requirements.txt" | cut -d' ' -f1)"

if ! [ -x "$venv/bin/python" ] || [ "$(cat "$req_stamp" 2>/dev/null)" != "$want" ]; then
    command -v "$python" >/dev/null || { echo "setup_venv.sh: no $python on PATH (set PYTHON)" >&2; exit 1; }
    "$python" -c 'import sys; sys.exit(sys.version_info < (3, 9))' \
        || { echo "setup_venv.sh: $python is older than Python 3.9" >&2; exit 1; }
    [ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
    "$venv/bin/python" -m pip --disable-pip-version-check --quiet install -r "$here/requirements.txt"
    echo "$want" > "$req_stamp"
fi

# The wheel: abi3, so one file serves every CPython >= 3.9.
rm -rf "$wheels"
CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$root/target}" "$venv/bin/maturin" build --release \
    --manifest-path "$here/Cargo.toml" --interpreter "$venv/bin/python" --out "$wheels" >&2
wheel="$(ls "$wheels"/lcrl_gym-*.whl)"
sum="$(sha256sum "$wheel" | cut -d' ' -f1)"
if [ "$(cat "$wheel_stamp" 2>/dev/null)" != "$sum" ] || ! "$venv/bin/python" -c 'import lcrl_gym' 2>/dev/null; then
    "$venv/bin/python" -m pip --disable-pip-version-check --quiet install --no-deps --force-reinstall "$wheel"
    echo "$sum" > "$wheel_stamp"
fi
"$venv/bin/python" -c 'import lcrl_gym' \
    || { echo "setup_venv.sh: lcrl_gym does not import in $venv" >&2; exit 1; }
echo "setup_venv.sh: $venv ready with $(basename "$wheel")"
