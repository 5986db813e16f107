"""The learning benchmark's scenarios (failures told three ways, ties) and its optional
BoTorch peer: a clear error without the bench extra, and a short run with it."""

from __future__ import annotations

import builtins
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

from benchmarks.learning_bench import (
    REPORT_SEEDS,
    TUNING_SEEDS,
    Scenario,
    _answer,
    make_utility,
    run_one,
)
from services.learner.config import LearnerConfig
from shared.action_space import ActionSpace

SPACE = ActionSpace.paper_default()


def test_tuning_and_report_seeds_are_disjoint() -> None:
    assert not set(TUNING_SEEDS) & set(REPORT_SEEDS)


@pytest.mark.parametrize("fail_as", ["fell", "solve_failed", "timed_out"])
def test_failures_are_told_as_asked(fail_as: str) -> None:
    util = make_utility("bump", SPACE, np.random.default_rng(0))
    sc = Scenario(fail_rate=0.5, fail_as=fail_as, tie_band=0.05)
    run = run_one(SPACE, LearnerConfig(), util, 0, 8, sc)
    assert run.best_u.shape == (8,) and np.all((run.best_u >= 0) & (run.best_u <= 1))
    assert run.cpu is not None and np.all(run.cpu >= 0)
    assert np.nanmax(run.changed) <= 1.0 and 0.0 <= run.ties <= 1.0


def test_of_three_gaits_the_operator_names_the_best_over_each_other() -> None:
    u = np.array([0.2, 0.9, 0.5])
    rng = np.random.default_rng(0)
    prefs, ties = _answer(u, rng, Scenario(sigma_op=1e-6), [0, 1, 2], False)
    assert ties is None and prefs == [(1, 0), (1, 2)]
    # noisy: the winner is the one perceived best, over both others
    wins = [_answer(u, rng, Scenario(sigma_op=0.3), [0, 1, 2], False)[0][0][0]
            for _ in range(400)]
    assert wins.count(1) > wins.count(2) > wins.count(0) > 0
    # a perceived lead within the tie band: no preference among the three
    prefs, ties = _answer(np.array([0.5, 0.5, 0.2]), rng,
                          Scenario(sigma_op=1e-6, tie_band=0.01), [0, 1, 2], False)
    assert prefs == [] and ties == [(0, 1), (0, 2), (1, 2)]


def test_a_run_with_three_gaits_per_batch() -> None:
    util = make_utility("bump", SPACE, np.random.default_rng(0))
    run = run_one(SPACE, LearnerConfig(), util, 0, 6, Scenario(), n_per_iteration=3)
    assert run.best_u.shape == (6,) and np.all((run.best_u >= 0) & (run.best_u <= 1))


def test_botorch_missing_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from benchmarks.botorch_peer import require_botorch

    real = builtins.__import__

    def no_botorch(name: str, *args: Any, **kwargs: Any) -> Any:
        if name.split(".")[0] in ("botorch", "torch"):
            raise ImportError(f"No module named {name!r}")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_botorch)
    with pytest.raises(SystemExit, match=r"bench"):
        require_botorch()


@pytest.mark.slow
def test_botorch_peer_runs_when_installed() -> None:
    pytest.importorskip("botorch")
    from benchmarks.botorch_peer import run_botorch

    util = make_utility("bump", SPACE, np.random.default_rng(1))
    run = run_botorch(SPACE, util, 1, 3, Scenario(), restarts=1, raw_samples=16)
    assert run.best_u.shape == (3,) and np.all(np.isfinite(run.best_u))
    # the same first (uniformly random) batch as the learner with this seed
    first = _learner_first_batch(1)
    assert run.samp_u[0] == pytest.approx(float(np.mean(util(np.asarray(first)))))


def _learner_first_batch(seed: int) -> list[np.ndarray]:
    from services.learner.linecospar import LineCoSparNLP

    return LineCoSparNLP(SPACE, random_seed=seed).ask()
