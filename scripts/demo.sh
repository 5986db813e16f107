#!/usr/bin/env bash
# Run the gaitpref CLI from the project's own virtual environment (created on first use).
# With no arguments: the main job on the embedded default.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/bootstrap.sh"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
venv="${GAITPREF_VENV:-$root/.venv}"
if [ "$#" -eq 0 ]; then
  # the whole loop embedded: redis-server, an optimizer worker, bridge, simulated robot,
  # simulated operator; all started here and stopped by pid at the end
  set -- demo --iterations 5
fi
exec "$venv/bin/gaitpref" "$@"
