"""Learner configurations: the paper's released algorithm and validation."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from services.learner.config import PAPER_LENGTHSCALES, LearnerConfig


def test_paper_configuration_is_the_released_code() -> None:
    cfg = LearnerConfig.paper()
    assert cfg.name == "paper"
    assert cfg.coordinates == "raw" and cfg.link == "probit"
    assert (cfg.signal_variance, cfg.preference_noise, cfg.jitter) == (0.005, 0.02, 1e-5)
    assert cfg.lengthscales == tuple(PAPER_LENGTHSCALES.values())
    assert not cfg.fit_hyperparameters
    assert (cfg.line_kind, cfg.snap_to_grid, cfg.n_lines, cfg.line_anchor_lag) == (
        "paper", False, 1, 1,
    )
    assert cfg.best_rule == "mean" and cfg.thompson_temperature == 1.0
    assert cfg.batch_rule == "self_sparring" and cfg.n_random_candidates == 0


def test_default_differs_where_measured() -> None:
    cfg = LearnerConfig()
    assert cfg.fit_hyperparameters and cfg.coordinates == "normalized"
    assert cfg.line_kind == "isotropic" and cfg.snap_to_grid
    assert cfg.n_lines > 1 and cfg.thompson_temperature < 1.0


def test_invalid_values_are_rejected() -> None:
    with pytest.raises(ValidationError):
        LearnerConfig(n_lines=0)
    with pytest.raises(ValidationError):
        LearnerConfig(line_anchor_lag=3)
    with pytest.raises(ValidationError):
        LearnerConfig(unknown=1)  # type: ignore[call-arg]
