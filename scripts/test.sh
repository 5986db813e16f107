#!/usr/bin/env bash
# The project's whole test run on a fresh machine: virtual env, installs, lint, types, tests.
# Integration tests start their own redis-server on a free loopback port (installed here if missing).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/bootstrap.sh
if ! command -v redis-server >/dev/null 2>&1; then
  echo "redis-server not found: installing it with apt-get" >&2
  if [ "$(id -u)" = 0 ]; then sudo_cmd=""; else sudo_cmd="sudo"; fi
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq redis-server >/dev/null
fi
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
