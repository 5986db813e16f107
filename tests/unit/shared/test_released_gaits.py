"""The one reader of the paper's released gaits (shared/data/icra2021)."""

from __future__ import annotations

import numpy as np
import pytest

from shared import bezier, released_gaits
from shared.errors import InputError
from shared.robot_model import NQ, AmberParams


def test_both_experiments_are_packaged_with_their_source() -> None:
    for name in released_gaits.EXPERIMENTS:
        assert released_gaits.data_path(name).is_file()
    source = (released_gaits.DATA_DIR / "SOURCE.md").read_text()
    assert "Tucker" in source and "ICRA" in source
    assert (released_gaits.DATA_DIR / "README.md").is_file()


def test_counts_of_the_released_experiments() -> None:
    assert len(released_gaits.entries("amber_p", converged_only=True)) == 22
    assert len(released_gaits.entries("amber_s", converged_only=True)) == 32
    for name in released_gaits.EXPERIMENTS:
        assert [e["index"] for e in released_gaits.entries(name)] == list(
            range(len(released_gaits.entries(name)))
        )


def test_a_star_as_a_bezier_gait() -> None:
    entry = released_gaits.entry("amber_p", 19)
    gait = released_gaits.bezier_gait(entry)
    tp = entry["trajectory_params"]
    assert (gait.theta_plus, gait.theta_minus) == (tp["PHIP0"], tp["PHIPF"])
    # pposition = [PHIPF, PHIP0] holds the same phase range before rounding
    np.testing.assert_allclose(entry["pposition"], [gait.theta_minus, gait.theta_plus], atol=1e-6)
    assert gait.step_time_s == tp["T_v1"]
    raw = entry["bezier"]["matrix"]
    np.testing.assert_array_equal(gait.alpha, bezier.paper_to_project_alpha(raw))
    assert abs(gait.phase(gait.x0[:NQ], AmberParams().phase_coefficients())) < 1e-3


def test_unknown_experiment_and_index_are_refused() -> None:
    with pytest.raises(InputError, match="experiment"):
        released_gaits.entries("amber_x")
    with pytest.raises(InputError, match="index"):
        released_gaits.entry("amber_p", 999)


def test_bezier_gait_refuses_bad_input() -> None:
    gait = released_gaits.bezier_gait(released_gaits.entry("amber_p", 19))
    with pytest.raises(InputError, match="alpha"):
        bezier.BezierGait(np.zeros((4, 5)), 0.0, 1.0, gait.x0, 0.7)
    with pytest.raises(InputError, match="x0"):
        bezier.BezierGait(gait.alpha, 0.0, 1.0, np.zeros(13), 0.7)
    with pytest.raises(InputError, match="theta_minus"):
        bezier.BezierGait(gait.alpha, 0.1, 0.1, gait.x0, 0.7)
