#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv and install gaitpref into it, and
# with apt-get what is missing: redis-server (the demo's and the tests' broker) and libgomp1 (the
# OpenMP runtime the Pinocchio wheel links; a Debian without gcc lacks it).
# Idempotent: re-running only installs what changed. Prints nothing on success unless VERBOSE=1.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${GAITPREF_VENV:-$root/.venv}"
python="${PYTHON:-python3}"
bash "$root/scripts/apt-install.sh" redis-server:redis-server libgomp1
# (a venv without pip is one whose creation failed half-way: made again)
if ! "$venv/bin/python" -m pip --version >/dev/null 2>&1; then
  if ! "$python" -m venv --clear "$venv" >/dev/null 2>&1; then
    # Debian's own Python has venv's ensurepip in a package of its own
    version="$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
    bash "$root/scripts/apt-install.sh" "python$version-venv"
    "$python" -m venv --clear "$venv"
  fi
fi
stamp="$venv/.gaitpref-installed"
if [ ! -f "$stamp" ] || [ "$root/pyproject.toml" -nt "$stamp" ]; then
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
  "$venv/bin/python" -m pip install -q --disable-pip-version-check -e "$root[dev]"
  touch "$stamp"
fi
