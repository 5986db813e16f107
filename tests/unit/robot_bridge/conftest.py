"""Fixtures of the robot-bridge unit tests: the paper's released a* gait (AMBER-P index 19)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from services.robot_bridge.gaits import load_released, reference_dir

REPO_ROOT = Path(__file__).resolve().parents[3]
AMBER_P = reference_dir(REPO_ROOT) / "icra2021" / "amber_p.json"


@pytest.fixture(scope="session")
def released_a_star() -> dict[str, Any]:
    """AMBER-P a* (index 19) as released by the paper."""
    if not AMBER_P.exists():
        pytest.skip(f"reference data absent: {AMBER_P}")
    return load_released(AMBER_P, 19)
