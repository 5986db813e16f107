"""One set of physical rules: the NLP's design rules lie inside the simulators' fall rules, and
both sides take their numbers from shared.physical_rules."""

from __future__ import annotations

import pytest

from services.optimizer_worker.simulate import FallLimits
from services.optimizer_worker.solver import DEFAULT_MU_DESIGN_FRACTION, design_friction_coefficient
from shared.physical_rules import RULES, PhysicalRules
from shared.robot_model import AmberParams
from shared.robot_sim import SimOptions
from shared.schemas.gait import SolverOptions


def test_every_design_rule_lies_strictly_inside_its_fall_rule() -> None:
    margins = RULES.margins(AmberParams())
    assert set(margins) == {
        "friction coefficient mu - mu_design [-]", "normal force [N]",
        "swing-toe height at mid-swing [m]", "hip height [m]",
    }
    assert all(m > 0 for m in margins.values()), margins
    assert margins["friction coefficient mu - mu_design [-]"] == pytest.approx(0.12)


def test_the_nlp_and_the_simulators_read_the_same_rules() -> None:
    params = AmberParams()
    opts, sim, fall = SolverOptions(), SimOptions(), FallLimits()
    assert design_friction_coefficient(params, opts) == pytest.approx(RULES.mu_design(params))
    assert RULES.mu_design_fraction == DEFAULT_MU_DESIGN_FRACTION
    assert opts.min_normal_force_n == RULES.min_normal_force_n
    assert opts.swing_clearance_m == RULES.swing_clearance_m
    assert sim.friction_coefficient is None  # the model's mu, as the NLP's cone
    assert sim.slip_time_s == RULES.slip_time_s
    assert sim.max_scuff_depth_m == RULES.max_scuff_depth_m
    assert sim.min_hip_height_m == fall.min_hip_height_m == RULES.min_hip_height_m
    assert sim.max_pitch_rad == RULES.max_pitch_rad
    assert fall.min_normal_force_n == RULES.liftoff_normal_force_n


def test_the_rules_are_frozen() -> None:
    with pytest.raises(AttributeError):
        RULES.min_normal_force_n = 0.0  # type: ignore[misc]
    assert PhysicalRules() == RULES
