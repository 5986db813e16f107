"""Gait commands from the paper's released gaits (ICRA 2021 ``icra2021/amber_*.json``).

The released data store the Bezier matrix in the paper's output order (RK, RH, LH, LK); it is
reordered with :func:`shared.bezier.paper_to_project_alpha`. The phase range
is ``theta_plus = PHIP0``, ``theta_minus = PHIPF``, and ``x0`` is used as stored.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from shared import bezier
from shared.errors import InputError
from shared.robot_model import AmberParams
from shared.schemas.bridge import ControllerGains, GaitCommand, Perturbation


def reference_dir(repo_root: Path) -> Path:
    """``<repo_root>/../shared/reference`` (the reference data live beside the repository)."""
    return Path(repo_root).resolve().parent / "shared" / "reference"


def load_released(path: Path, index: int) -> dict[str, Any]:
    """One entry of ``visited_actions`` of a released-gait file.

    Raises:
        InputError: if the file is missing or the index is out of range.
    """
    if not path.exists():
        raise InputError("path", f"{path} does not exist", "point at icra2021/amber_p.json")
    entries: list[dict[str, Any]] = json.loads(path.read_text())["visited_actions"]
    if not 0 <= index < len(entries):
        raise InputError("index", f"{index} not in [0, {len(entries)})", "pick a listed gait")
    return entries[index]


def command_from_released(
    entry: dict[str, Any],
    *,
    trial_id: str,
    model_id: str | None = None,
    n_steps: int | None = 20,
    duration_s: float | None = None,
    gains: ControllerGains | None = None,
    perturbations: list[Perturbation] | None = None,
) -> GaitCommand:
    """The :class:`GaitCommand` of a released gait entry.

    Args:
        entry: one ``visited_actions`` item.
        trial_id: id of the trial.
        model_id: model id to stamp (default: the default :class:`AmberParams`' id, the
            variant that reproduces the released gaits).
        n_steps: steps to walk; duration_s: or how long [s].
        gains: controller gains (default exact linearization, eps = 15).
        perturbations: scheduled perturbations.
    """
    tp = entry["trajectory_params"]
    return GaitCommand(
        trial_id=trial_id,
        model_id=model_id or AmberParams().model_id,
        alpha=bezier.paper_to_project_alpha(entry["bezier"]["matrix"]).tolist(),
        step_time_s=float(tp["T_v1"]),
        theta_plus=float(tp["PHIP0"]),
        theta_minus=float(tp["PHIPF"]),
        x0=[float(x) for x in entry["x0"]],
        gains=gains or ControllerGains(),
        n_steps=n_steps,
        duration_s=duration_s,
        perturbations=perturbations or [],
        action=[float(a) for a in entry["action"]],
        gait_id=f"released-{entry['index']}",
    )
