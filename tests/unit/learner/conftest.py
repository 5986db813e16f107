"""Shared fixtures of the learner tests: the paper's reference experiments."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from shared import released_gaits


@pytest.fixture()
def load_experiment() -> Callable[[str], dict[str, Any]]:
    """``load_experiment("amber_p")``: a released experiment (:mod:`shared.released_gaits`)."""
    return released_gaits.load_experiment
