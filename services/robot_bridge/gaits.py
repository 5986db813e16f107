"""Gait commands from the paper's released gaits (ICRA 2021, :mod:`shared.released_gaits`).

The released data are read only by :mod:`shared.released_gaits` (Bezier row order, phase range,
step time, ``x0``); this module turns one entry into a :class:`GaitCommand`.
"""

from __future__ import annotations

from typing import Any

from shared import released_gaits
from shared.robot_model import AmberParams
from shared.schemas.bridge import ControllerGains, GaitCommand, Perturbation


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
        entry: one ``visited_actions`` item (:func:`shared.released_gaits.entry`).
        trial_id: id of the trial.
        model_id: model id to stamp (default: the default :class:`AmberParams`' id, the
            variant that reproduces the released gaits).
        n_steps: steps to walk; duration_s: or how long [s].
        gains: controller gains (default exact linearization, eps = 15).
        perturbations: scheduled perturbations.
    """
    return GaitCommand(
        trial_id=trial_id,
        model_id=model_id or AmberParams().model_id,
        **released_gaits.bezier_gait(entry).wire_fields(),
        gains=gains or ControllerGains(),
        n_steps=n_steps,
        duration_s=duration_s,
        perturbations=perturbations or [],
        action=released_gaits.action(entry),
        gait_id=f"released-{entry['index']}",
    )
