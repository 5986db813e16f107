#!/usr/bin/env bash
# The project's whole test run on a fresh machine: virtual env, installs, lint, types, tests.
# Integration tests start their own redis-server on a free loopback port (bootstrap.sh installs
# it if missing) and make their TLS certificates with openssl; the operator console's test drives
# it under tmux (both installed here if missing).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/bootstrap.sh
bash scripts/apt-install.sh openssl:openssl tmux:tmux
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
venv="${GAITPREF_VENV:-$root/.venv}"
"$venv/bin/ruff" check shared services tests benchmarks
"$venv/bin/mypy"
"$venv/bin/lint-imports"
"$venv/bin/python" -m pytest "$@"
# The compose stack with a real Docker engine, after pytest so its log stands apart (README,
# "Deployment"; root, installs Docker if missing). GAITPREF_COMPOSE_SMOKE=0 skips it.
if [ "${GAITPREF_COMPOSE_SMOKE:-1}" != 0 ]; then
  bash scripts/compose-smoke.sh
fi
