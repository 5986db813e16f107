"""Shared fixtures of the learner tests: the paper's reference experiments."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parents[3]
REFERENCE = REPO_ROOT.parent / "shared" / "reference" / "icra2021"


def _load(name: str) -> dict[str, Any]:
    path = REFERENCE / f"{name}.json"
    if not path.is_file():
        pytest.skip(f"reference data {path} is absent (it lives beside the repo, not in it)")
    return dict(json.loads(path.read_text()))


@pytest.fixture()
def load_experiment() -> Callable[[str], dict[str, Any]]:
    """``load_experiment("amber_p")``: a reference experiment (skips if the data is absent)."""
    return _load
