"""The gait NLP's structure, its pieces and its initial guess (no IPOPT solve here)."""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
import pytest

from services.optimizer_worker import collocation as col
from shared import bezier
from shared.robot_model import AmberParams


@pytest.fixture(scope="module")
def nlp() -> col.GaitNlp:
    return col.build_nlp(
        AmberParams(),
        col.NlpStructure(
            n_nodes=7, scheme="hermite_simpson", epsilon=15.0, min_normal_force_n=10.0
        ),
    )


def test_layout_round_trip(nlp: col.GaitNlp) -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=nlp.layout.n_x)
    parts = nlp.layout.unpack(x)
    assert parts["q"].shape == (13, 7)
    assert parts["alpha"].shape == (4, 6)
    assert np.array_equal(nlp.layout.pack(parts), x)


def test_alpha_symbol_matches_layout(nlp: col.GaitNlp) -> None:
    """The NLP reads alpha in the same (row-major) order as Layout.unpack."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=nlp.layout.n_x)
    parts = nlp.layout.unpack(x)
    alpha_expr = ca.reshape(nlp.x[nlp.layout.alpha], 6, 4).T
    f = ca.Function("alpha", [nlp.x], [alpha_expr])
    assert np.allclose(np.asarray(f(x)), parts["alpha"])


def test_dimensions(nlp: col.GaitNlp) -> None:
    assert nlp.g.shape[0] == nlp.lbg.size == nlp.ubg.size
    assert nlp.p.shape[0] == col.N_PARAM
    names = {name.split("[")[0] for name, _, _ in nlp.blocks}
    for required in (
        "dynamics", "stance_accel", "hs_interp", "hs_simpson", "virtual_closed_loop",
        "normal_force", "friction", "swing_height", "stance_position_0", "virtual_y_0",
        "virtual_yd_0", "impact", "periodicity", "velocity_lo", "velocity_hi", "clearance",
        "impact_velocity_lo", "impact_velocity_hi", "step_length_lo", "step_length_hi",
    ):
        assert required in names, required
    # blocks tile g exactly
    ends = [(s, e) for _, s, e in nlp.blocks]
    assert ends[0][0] == 0 and ends[-1][1] == nlp.lbg.size
    assert all(a[1] == b[0] for a, b in itertools.pairwise(ends))


def test_trapezoidal_has_one_point_per_node() -> None:
    s = col.NlpStructure(n_nodes=6, scheme="trapezoidal", epsilon=15.0, min_normal_force_n=10.0)
    assert s.n_points == 6
    nlp = col.build_nlp(AmberParams(), s)
    assert any(name.startswith("trapezoid") for name, _, _ in nlp.blocks)


def test_manifold_configuration_pins_stance_toe_and_matches_phase() -> None:
    params = AmberParams()
    seed = col.PAPER_ASTAR_SEED
    from services.optimizer_worker.dynamics import build_dynamics

    dyn = build_dynamics(params)
    c = params.phase_coefficients()
    for tau in (0.0, 0.3, 0.54, 1.0):
        q = col.manifold_configuration(params, seed.alpha, seed.theta_plus, seed.theta_minus, tau)
        _, p_right = dyn.toe_pos(q)
        assert np.allclose(np.asarray(p_right).ravel(), 0.0, atol=1e-12)
        assert np.allclose(q[3:], bezier.evaluate(seed.alpha, tau))
        theta = seed.theta_plus + tau * (seed.theta_minus - seed.theta_plus)
        assert c @ q == pytest.approx(theta, abs=1e-12)
        # symbolic twin agrees
        qs = col.manifold_configuration(
            params, ca.DM(seed.alpha), seed.theta_plus, seed.theta_minus, tau
        )
        assert np.allclose(np.asarray(ca.evalf(qs)).ravel(), q)


def test_virtual_constraints_vanish_on_the_manifold() -> None:
    params = AmberParams()
    seed = col.PAPER_ASTAR_SEED
    vc = col.virtual_constraint_function(params, epsilon=15.0)
    tau, h = 0.4, 1e-5

    def q_of(t: float) -> np.ndarray:
        return np.asarray(
            col.manifold_configuration(params, seed.alpha, seed.theta_plus, seed.theta_minus, t)
        )

    rate = 1.3  # dtau/dt [1/s]: any constant rate
    q = q_of(tau)
    v = (q_of(tau + h) - q_of(tau - h)) / (2 * h) * rate
    a = (q_of(tau + h) - 2 * q + q_of(tau - h)) / h**2 * rate**2
    y, yd, ydd, _, tau_out = vc(q, v, a, seed.alpha, seed.theta_plus, seed.theta_minus)
    assert float(tau_out) == pytest.approx(tau, abs=1e-12)
    assert np.max(np.abs(np.asarray(y))) < 1e-12
    assert np.max(np.abs(np.asarray(yd))) < 1e-6
    assert np.max(np.abs(np.asarray(ydd))) < 1e-3
    # and do not vanish off it
    y2 = vc(q + 0.01, v, a, seed.alpha, seed.theta_plus, seed.theta_minus)[0]
    assert np.max(np.abs(np.asarray(y2))) > 1e-3


def test_initial_guess_is_within_bounds_and_nearly_feasible(nlp: col.GaitNlp) -> None:
    x0 = col.guess_from_seed(nlp, col.PAPER_ASTAR_SEED)
    assert np.all(x0 >= nlp.lbx) and np.all(x0 <= nlp.ubx)
    p = np.r_[col.PAPER_ASTAR_SEED.action, [0.005, 0.0, 0.0, 0.005, 0.005]]
    g = np.asarray(ca.Function("g", [nlp.x, nlp.p], [nlp.g])(x0, p)).ravel()
    by_name = {name: (s, e) for name, s, e in nlp.blocks}
    s, e = by_name["stance_position_0"]
    assert np.max(np.abs(g[s:e])) < 1e-9
    s, e = by_name["virtual_y_0"]
    assert np.max(np.abs(g[s:e])) < 1e-9
    # the essential values of the seed are those of the paper's a* gait (within a few percent)
    ess = np.asarray(nlp.evaluate(x0, p)[0]).ravel()
    assert ess[4] == pytest.approx(0.319, rel=0.05)
    assert ess[2] > 0.05


def test_resample_keeps_globals_and_end_points(nlp: col.GaitNlp) -> None:
    fine = col.build_nlp(
        AmberParams(),
        col.NlpStructure(
            n_nodes=9, scheme="hermite_simpson", epsilon=15.0, min_normal_force_n=10.0
        ),
    )
    x = col.guess_from_seed(nlp, col.PAPER_ASTAR_SEED)
    y = col.resample(nlp, x, fine)
    a, b = nlp.layout.unpack(x), fine.layout.unpack(y)
    assert b["q"].shape == (17, 7)
    for name in ("T", "alpha", "theta_plus", "theta_minus", "impulse"):
        assert np.allclose(a[name], b[name])
    for name in ("q", "v", "u"):
        assert np.allclose(a[name][[0, -1]], b[name][[0, -1]])
    # the fine guess interpolates the coarse one: midway point of the coarse mesh is matched
    assert np.allclose(b["q"][8], a["q"][6])


def test_friction_cone_function_is_negative_exactly_inside_the_design_cone() -> None:
    cone = col.friction_cone_function(0.48)
    assert np.allclose(np.asarray(cone([10.0, 100.0])).ravel(), [10.0 - 48.0, -10.0 - 48.0])
    inside = [[47.9, 100.0], [-47.9, 100.0], [0.0, 1.0]]
    outside = [[48.1, 100.0], [-48.1, 100.0], [1.0, 0.0]]
    assert all(np.max(np.asarray(cone(f))) < 0 for f in inside)
    assert all(np.max(np.asarray(cone(f))) > 0 for f in outside)


def test_clearance_profile_vanishes_at_the_ends_and_peaks_at_mid_swing() -> None:
    tau = np.linspace(0.0, 1.0, 201)
    prof = col.clearance_profile(tau, 0.015)
    assert prof[0] == prof[-1] == 0.0
    assert prof[100] == pytest.approx(0.015) and np.max(prof) == pytest.approx(0.015)


def test_swing_clearance_function_matches_pinocchio_toe_height() -> None:
    import pinocchio as pin

    from services.optimizer_worker.dynamics import build_dynamics
    from shared.robot_model import LEFT_TOE, build_pinocchio_model

    params = AmberParams()
    f = col.swing_clearance_function(build_dynamics(params))
    model = build_pinocchio_model(params)
    data = model.createData()
    seed = col.PAPER_ASTAR_SEED
    for tau in (0.2, 0.5, 0.8):
        q = col.manifold_configuration(params, seed.alpha, seed.theta_plus, seed.theta_minus, tau)
        pin.framesForwardKinematics(model, data, q)
        z = data.oMf[model.getFrameId(LEFT_TOE)].translation[2]
        height, margin = (float(v) for v in f(q, tau, 0.02))
        assert height == pytest.approx(z, abs=1e-12)
        assert margin == pytest.approx(z - 0.02 * 4 * tau * (1 - tau), abs=1e-12)


def test_design_friction_above_mu_is_refused_by_the_nlp() -> None:
    from shared.errors import InputError

    s = col.NlpStructure(
        n_nodes=5, scheme="hermite_simpson", epsilon=15.0, min_normal_force_n=10.0,
        mu_design=0.7,
    )
    with pytest.raises(InputError) as info:
        col.build_nlp(AmberParams(), s)
    assert info.value.field == "structure.mu_design"


def test_margins_enter_the_friction_and_swing_rows() -> None:
    """The friction rows use mu_design and the swing rows the capped clearance profile."""
    params = AmberParams()
    s = col.NlpStructure(
        n_nodes=5, scheme="hermite_simpson", epsilon=15.0, min_normal_force_n=10.0,
        mu_design=0.3, swing_clearance_m=0.02,
    )
    nlp = col.build_nlp(params, s)
    x0 = col.guess_from_seed(nlp, col.PAPER_ASTAR_SEED)
    parts = nlp.layout.unpack(x0)
    parts["lam"][:, 0], parts["lam"][:, 1] = 30.0, 100.0
    parts["impulse"] = np.array([3.0, 10.0])
    x = nlp.layout.pack(parts)
    g_fun = ca.Function("g", [nlp.x, nlp.p], [nlp.g])
    by_name = {name: (st, e) for name, st, e in nlp.blocks}

    def rows(name: str, p: np.ndarray) -> np.ndarray:
        st, e = by_name[name]
        return np.asarray(g_fun(x, p)).ravel()[st:e]

    delta = np.array([0.005, 0.0, 0.0, 0.005, 0.005])
    p = np.r_[col.PAPER_ASTAR_SEED.action, delta]
    assert np.allclose(rows("friction[3]", p), [30.0 - 30.0, -30.0 - 30.0])
    assert np.allclose(rows("impulse_friction", p), [0.0, -6.0])
    # swing rows: toe height minus the profile at the point's phase
    dyn_f = col.swing_clearance_function(nlp.dynamics)
    vc = col.virtual_constraint_function(params, epsilon=15.0)
    k = 4
    tau_k = float(vc(parts["q"][k], parts["v"][k], parts["a"][k], parts["alpha"],
                     parts["theta_plus"], parts["theta_minus"])[4])
    height = float(dyn_f(parts["q"][k], tau_k, 0.0)[0])
    assert float(rows(f"swing_height[{k}]", p)[0]) == pytest.approx(
        height - 0.02 * 4 * tau_k * (1 - tau_k), abs=1e-12)
    # capped by the clearance target a_2 - delta_2
    low = p.copy()
    low[2] = 0.01
    assert float(rows(f"swing_height[{k}]", low)[0]) == pytest.approx(
        height - 0.01 * 4 * tau_k * (1 - tau_k), abs=1e-12)
