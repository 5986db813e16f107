"""ActionSpace: paper Table I, grid, snapping, validation and the learner's helpers."""

from __future__ import annotations

import numpy as np
import pytest

from shared.action_space import ACTION_NAMES, ActionParameter, ActionSpace
from shared.errors import InputError


@pytest.fixture()
def space() -> ActionSpace:
    return ActionSpace.paper_default()


def test_paper_table_one(space: ActionSpace) -> None:
    assert space.names == ACTION_NAMES
    assert space.grid_shape == (7, 4, 8, 7, 5)
    assert space.grid_size == 7840
    np.testing.assert_allclose(space.lower, [0.3, 0.4, 0.05, -0.8, 0.2])
    np.testing.assert_allclose(space.upper, [0.6, 0.7, 0.19, -0.2, 0.4])
    np.testing.assert_allclose(space.discretization, [0.05, 0.1, 0.02, 0.1, 0.05])


def test_grid_is_c_order_and_on_grid(space: ActionSpace) -> None:
    g = space.grid()
    assert g.shape == (7840, 5)
    np.testing.assert_allclose(g[0], space.lower)
    np.testing.assert_allclose(g[-1], space.upper)
    np.testing.assert_allclose(g[1], [0.3, 0.4, 0.05, -0.8, 0.25])  # last parameter fastest
    assert all(space.is_on_grid(a) for a in g[::97])


def test_grid_indices_invert_grid(space: ActionSpace) -> None:
    g = space.grid()
    np.testing.assert_array_equal(space.grid_indices(g), np.arange(space.grid_size))


def test_snap_and_snap_many_agree(space: ActionSpace) -> None:
    rng = np.random.default_rng(0)
    pts = space.from_normalized(rng.random((50, 5)))
    many = space.snap_many(pts)
    for p, s in zip(pts, many, strict=True):
        np.testing.assert_array_equal(space.snap(p), s)
        assert space.is_on_grid(s)
        assert np.all(np.abs(s - p) <= space.discretization / 2 + 1e-12)


def test_normalized_round_trip(space: ActionSpace) -> None:
    rng = np.random.default_rng(1)
    pts = space.from_normalized(rng.random((10, 5)))
    np.testing.assert_allclose(space.from_normalized(space.normalized(pts)), pts)
    np.testing.assert_allclose(space.normalized(space.lower), 0.0)
    np.testing.assert_allclose(space.normalized(space.upper), 1.0)


def test_grid_point(space: ActionSpace) -> None:
    np.testing.assert_allclose(space.grid_point((1, 0, 0, 0, 0)), [0.35, 0.4, 0.05, -0.8, 0.2])
    with pytest.raises(InputError, match=r"index\.clearance_tau"):
        space.grid_point((0, 4, 0, 0, 0))
    with pytest.raises(InputError, match="index"):
        space.grid_point((0, 0))


def test_random_grid_actions_distinct_and_on_grid(space: ActionSpace) -> None:
    pts = space.random_grid_actions(np.random.default_rng(2), 200)
    assert len(np.unique(space.grid_indices(pts))) == 200
    assert all(space.is_on_grid(p) for p in pts)
    with pytest.raises(InputError, match="n"):
        space.random_grid_actions(np.random.default_rng(2), space.grid_size + 1)


def test_check_names_field_and_fix(space: ActionSpace) -> None:
    with pytest.raises(InputError, match=r"action\.step_length_m.*outside") as ei:
        space.check([0.4, 0.5, 0.09, -0.6, 0.5])
    assert ei.value.field == "action.step_length_m"
    with pytest.raises(InputError, match="expected 5"):
        space.check([0.4, 0.5])
    with pytest.raises(InputError, match="finite"):
        space.check([np.nan, 0.5, 0.09, -0.6, 0.3])
    with pytest.raises(InputError, match="numeric"):
        space.check(np.array(["a", "0.5"], dtype=object))


def test_other_parameter_sets_work() -> None:
    sp = ActionSpace.from_parameters(
        [
            ActionParameter(name="x_m", unit="m", lower=0.0, upper=1.0, discretization=0.25),
            ActionParameter(name="y_s", unit="s", lower=-1.0, upper=1.0, discretization=1.0),
        ]
    )
    assert sp.grid_shape == (5, 3)
    assert sp.as_dict([0.5, 0.0]) == {"x_m": 0.5, "y_s": 0.0}
    with pytest.raises(InputError, match="duplicate"):
        ActionSpace.from_parameters([sp.parameters[0], sp.parameters[0]])
    with pytest.raises(ValueError, match="swap"):
        ActionParameter(name="z", unit="-", lower=1.0, upper=0.0, discretization=0.1)
