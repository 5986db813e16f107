#!/usr/bin/env bash
# Run the gaitpref CLI from the project's own virtual environment (created on first use).
# With no arguments: the main job on the embedded default.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/bootstrap.sh"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
venv="${GAITPREF_VENV:-$root/.venv}"
if [ "$#" -eq 0 ]; then
  set -- solve --velocity 0.44 --clearance-tau 0.54 --clearance 0.076 --impact-velocity -0.6 --step-length 0.32
fi
exec "$venv/bin/gaitpref" "$@"
