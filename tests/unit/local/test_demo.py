"""The embedded demo's simulated operator and its hidden utility (pure parts, no processes)."""

from __future__ import annotations

import numpy as np
import pytest

from services.local.demo import HiddenUtility, SimulatedOperator
from shared.action_space import ActionSpace
from shared.schemas.experiment import ExperimentState, SlotState

SPACE = ActionSpace.paper_default()


def _prompt(actions: dict[str, list[float]]) -> ExperimentState:
    return ExperimentState(
        experiment_id="demo-test", iteration=4, phase="awaiting_preference",
        slots=[SlotState(slot=s, action=a, status="walked") for s, a in actions.items()],
        judge=list(actions), preference_key="gaitpref/experiments/demo-test/preference",
        iterations_done=4, t_unix_s=0.0,
    )


def test_hidden_utility_peaks_at_its_optimum_and_is_normalized_over_the_grid() -> None:
    utility = HiddenUtility(SPACE, random_seed=3)
    grid = SPACE.grid()
    values = utility(grid)
    assert values.shape == (len(grid),)
    assert utility.normalized(utility.optimum) == pytest.approx(1.0)
    assert float(np.max(values)) == pytest.approx(float(utility(utility.optimum)[0]))
    lowest = grid[int(np.argmin(values))]
    assert utility.normalized(lowest) == pytest.approx(0.0)
    # the same seed hides the same utility
    assert np.array_equal(HiddenUtility(SPACE, random_seed=3).optimum, utility.optimum)


def test_operator_prefers_the_better_gait_with_little_noise() -> None:
    utility = HiddenUtility(SPACE, random_seed=1)
    grid = SPACE.grid()
    values = utility(grid)
    best, worst = grid[int(np.argmax(values))], grid[int(np.argmin(values))]
    operator = SimulatedOperator(client=None, utility=utility, noise=1e-6, random_seed=0)
    pref = operator.judge(_prompt({"A": worst.tolist(), "B": best.tolist()}))
    assert not pref.no_preference
    assert [(p.winner, p.loser) for p in pref.pairs] == [("B", "A")]
    assert pref.experiment_id == "demo-test" and pref.iteration == 4
    assert pref.operator == "simulated" and "best B" in pref.reason


def test_operator_answers_no_preference_between_equal_gaits() -> None:
    utility = HiddenUtility(SPACE, random_seed=1)
    same = utility.optimum.tolist()
    pref = SimulatedOperator(client=None, utility=utility).judge(_prompt({"A": same, "B": same}))
    assert pref.no_preference and not pref.pairs


def test_operator_noise_flips_close_calls_at_the_probit_rate() -> None:
    utility = HiddenUtility(SPACE, random_seed=2)
    grid = SPACE.grid()
    values = utility(grid)
    order = np.argsort(values)
    a, b = grid[order[-1]], grid[order[-2]]  # the two best grid gaits: a close call
    diff = float(utility(a)[0] - utility(b)[0])
    noise = diff  # P(a > b) = Phi(1 / sqrt(2)) = 0.760
    operator = SimulatedOperator(client=None, utility=utility, noise=noise, random_seed=0)
    prompt = _prompt({"A": a.tolist(), "B": b.tolist()})
    wins = sum(operator.judge(prompt).pairs[0].winner == "A" for _ in range(2000))
    assert wins / 2000 == pytest.approx(0.760, abs=0.03)
