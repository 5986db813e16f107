"""Lines through a*: bounds, spacing, anchor, snapping, and the paper's construction."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.line_search_space import grid_line, isotropic_line, paper_line, points_along
from shared.action_space import ActionSpace
from shared.errors import InputError


@pytest.fixture()
def space() -> ActionSpace:
    return ActionSpace.paper_default()


def test_points_along_is_maximal_and_ordered() -> None:
    lo, hi = np.zeros(2), np.ones(2)
    pts = points_along(np.array([0.5, 0.5]), np.array([0.2, 0.1]), lo, hi)
    ns = (pts[:, 0] - 0.5) / 0.2
    np.testing.assert_allclose(ns, np.arange(-2, 3))  # 0.1..0.9: one more step leaves [0, 1]
    assert np.all(pts >= lo) and np.all(pts <= hi)
    with pytest.raises(InputError, match="step"):
        points_along(np.zeros(2), np.zeros(2), lo, hi)


def test_paper_line_geometry(space: ActionSpace) -> None:
    best = np.array([0.4, 0.5, 0.09, -0.6, 0.35])
    pts = paper_line(space, best, np.random.default_rng(0))
    assert any(np.allclose(p, best) for p in pts)
    d = np.diff(pts, axis=0) / space.discretization
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)  # consecutive: one delta * u
    assert np.all(pts >= space.lower - 1e-12) and np.all(pts <= space.upper + 1e-12)
    # extended by one more step it would leave the bounds at both ends
    for end, sgn in ((pts[-1], 1.0), (pts[0], -1.0)):
        nxt = end + sgn * d[0] * space.discretization
        assert np.any(nxt < space.lower) or np.any(nxt > space.upper)
    assert not all(space.is_on_grid(p) for p in pts)  # off-grid points, as in the paper


def test_isotropic_line_snapped_unique_and_through_best(space: ActionSpace) -> None:
    rng = np.random.default_rng(1)
    best = space.grid()[1234]
    for _ in range(20):
        pts = isotropic_line(space, best, rng)
        assert all(space.is_on_grid(p) for p in pts)
        assert len(np.unique(space.grid_indices(pts))) == len(pts)
        assert any(np.array_equal(p, best) for p in pts)
        assert len(pts) >= 2


def test_grid_line_follows_the_direction(space: ActionSpace) -> None:
    best = space.grid()[0]  # the lower corner
    pts = grid_line(space, best, np.eye(5)[3], step_grid_units=1.0)
    # along impact velocity only: the 7 grid values of that parameter
    assert len(pts) == 7
    np.testing.assert_allclose(pts[:, 3], space.parameters[3].grid_values)
    np.testing.assert_allclose(pts[:, [0, 1, 2, 4]], np.tile(best[[0, 1, 2, 4]], (7, 1)))
    with pytest.raises(InputError, match="direction"):
        grid_line(space, best, np.zeros(5))
    with pytest.raises(InputError, match="step_grid_units"):
        grid_line(space, best, np.ones(5), step_grid_units=0.0)
