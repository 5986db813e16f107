"""The one reader of the paper's released gaits (ICRA 2021 data in ``shared/data/icra2021/``).

Tucker, Csomay-Shanklin, Ma, Ames, "Preference-Based Learning for User-Guided HZD Gait
Generation on Bipedal Walking Robots", ICRA 2021 (``shared/data/icra2021/SOURCE.md``). Two
experiments: ``amber_p`` (AMBER-3M, rigid point feet) and ``amber_s`` (spring feet).

Each entry of ``visited_actions`` is one action the paper's optimizer solved. As a
:class:`shared.bezier.BezierGait`:

* ``alpha``: ``bezier.matrix`` (rows in the paper's output order RK, RH, LH, LK) reordered to the
  project's q order with :func:`shared.bezier.paper_to_project_alpha`;
* phase range ``theta_plus = trajectory_params.PHIP0``, ``theta_minus = trajectory_params.PHIPF``
  (the values the robot's controller was given; ``pposition = [PHIPF, PHIP0]`` holds the same
  values before rounding to 6 decimals);
* ``step_time_s = trajectory_params.T_v1``; ``x0`` as stored (post-impact, right leg in stance).

A missing file is an error (:class:`shared.errors.InputError`), never a reason to skip.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import numpy as np

from shared.bezier import BezierGait, paper_to_project_alpha
from shared.errors import InputError

#: Where the released data are packaged.
DATA_DIR = Path(__file__).resolve().parent / "data" / "icra2021"
Experiment = Literal["amber_p", "amber_s"]
EXPERIMENTS: tuple[Experiment, ...] = ("amber_p", "amber_s")


def data_path(name: str) -> Path:
    """Path of the released file of experiment ``name`` (``"amber_p"`` or ``"amber_s"``).

    Raises:
        InputError: if ``name`` is not a released experiment or its file is missing.
    """
    if name not in EXPERIMENTS:
        raise InputError(
            "experiment", f"{name!r} is not a released experiment", "use amber_p or amber_s"
        )
    path = DATA_DIR / f"{name}.json"
    if not path.is_file():
        raise InputError(
            "experiment", f"{path} does not exist", "restore shared/data/icra2021 (git checkout)"
        )
    return path


@lru_cache(maxsize=len(EXPERIMENTS))
def _read(name: str) -> str:
    return data_path(name).read_text()


def load_experiment(name: str) -> dict[str, Any]:
    """The whole released experiment ``name`` (a fresh copy of the parsed JSON)."""
    return dict(json.loads(_read(name)))


def converged(entry: Mapping[str, Any]) -> bool:
    """Whether the paper's solve of this entry succeeded (``ipopt.success == 1``)."""
    return bool(entry["ipopt"]["success"] == 1)


def entries(name: str, *, converged_only: bool = False) -> list[dict[str, Any]]:
    """The ``visited_actions`` of experiment ``name`` (only the converged solves if asked)."""
    out: list[dict[str, Any]] = load_experiment(name)["visited_actions"]
    return [e for e in out if converged(e)] if converged_only else out


def entry(name: str, index: int) -> dict[str, Any]:
    """The entry with ``index`` (0-based, the data's own ``index`` field) of experiment ``name``.

    Raises:
        InputError: if no entry has that index.
    """
    found = [e for e in entries(name) if e["index"] == index]
    if not found:
        n = len(entries(name))
        raise InputError("index", f"{index} not in [0, {n}) of {name}", "pick a listed gait")
    return found[0]


def bezier_gait(entry: Mapping[str, Any]) -> BezierGait:
    """The :class:`BezierGait` of one released entry (see the module docstring)."""
    tp = entry["trajectory_params"]
    return BezierGait(
        alpha=paper_to_project_alpha(entry["bezier"]["matrix"]),
        theta_plus=float(tp["PHIP0"]),
        theta_minus=float(tp["PHIPF"]),
        x0=np.asarray(entry["x0"], dtype=float),
        step_time_s=float(tp["T_v1"]),
    )


def action(entry: Mapping[str, Any]) -> list[float]:
    """The action ``(5,)`` the entry was solved for (project order)."""
    return [float(a) for a in entry["action"]]


__all__ = [
    "DATA_DIR",
    "EXPERIMENTS",
    "action",
    "bezier_gait",
    "converged",
    "data_path",
    "entries",
    "entry",
    "load_experiment",
]
