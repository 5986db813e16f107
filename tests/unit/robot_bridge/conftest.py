"""Fixtures of the robot-bridge unit tests: the paper's released a* gait (AMBER-P index 19)."""

from __future__ import annotations

from typing import Any

import pytest

from shared import released_gaits


@pytest.fixture(scope="session")
def released_a_star() -> dict[str, Any]:
    """AMBER-P a* (index 19) as released by the paper."""
    return released_gaits.entry("amber_p", 19)
