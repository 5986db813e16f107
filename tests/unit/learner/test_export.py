"""The experiment export (:mod:`services.learner.export`): every trial, answer and a* of a record
as entries tagged by kind, the posterior of the stored learner, and both file formats."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.learner.experiment import make_learner
from services.learner.export import build_export, export_columns, gait_ids, write_export
from shared.action_space import ActionSpace
from shared.errors import InputError
from shared.schemas.bridge import TrialSummary
from shared.schemas.experiment import (
    ExperimentConfig,
    ExperimentRecord,
    IterationRecord,
    Preference,
    PreferencePair,
    ToldFeedback,
    TrialRecord,
)
from shared.schemas.export import ENTRY_KINDS, ExperimentExport
from shared.schemas.gait import EssentialValues, GaitResult


def _summary(tid: str, *, walked: bool, v: float, mcot: float | None) -> TrialSummary:
    return TrialSummary(
        robot_id="r", model_id="m", trial_id=tid, outcome="completed" if walked else "fell",
        walked=walked, fell=not walked, steps_taken=4 if walked else 1, duration_s=2.0,
        mean_forward_velocity_mps=v, mcot=mcot, tracking_error_rms_rad=0.01,
        peak_impact_velocity_mps=0.3, frames_received=2000, frames_lost=0)


def make_record() -> ExperimentRecord:
    """Two iterations: one answered B>A, one told automatically (gait B fell)."""
    cfg = ExperimentConfig(max_iterations=2)
    learner = make_learner(cfg, ActionSpace.paper_default())
    iterations = []
    for i, (walks, pref) in enumerate([((True, True), True), ((True, False), False)]):
        batch = [a.tolist() for a in learner.ask()]
        trials = [
            TrialRecord(slot=s, action=a, gait_id=f"g{i}{s}", solve_status="solved",
                        certified=None, trial_id=f"t{i}{s}", trial_attempts=1,
                        summary=_summary(f"t{i}{s}", walked=w, v=0.4 + 0.1 * k,
                                         mcot=0.2 if w else None),
                        command_at_unix_s=100.0 * i + k)
            for k, (s, a, w) in enumerate(zip("AB", batch, walks, strict=True))
        ]
        if pref:
            learner.tell([(1, 0)])
            p = Preference(experiment_id="x", iteration=i, operator="alice", reason="smooth",
                           pairs=[PreferencePair(winner="B", loser="A")])
            told = ToldFeedback(prefs=[(1, 0)], failed=[], ties=None, automatic=False)
        else:
            learner.tell([], failed=[1])
            p = None
            told = ToldFeedback(prefs=[], failed=[1], ties=None, automatic=True)
        iterations.append(IterationRecord(
            iteration=i, phase="told", trials=trials, proposed_at_unix_s=100.0 * i,
            told_at_unix_s=100.0 * i + 50, preference=p, told=told,
            a_star=learner.best().tolist(), a_star_mean=0.5,
            preference_received_at_unix_s=100.0 * i + 40 if pref else None))
    return ExperimentRecord(experiment_id="x", config=cfg, status="finished",
                            created_at_unix_s=0.0, updated_at_unix_s=200.0,
                            learner_state=learner.state_dict(), iterations=iterations)


def test_every_trial_answer_and_a_star_is_an_entry_in_order() -> None:
    rec = make_record()
    exp = build_export(rec, now_unix_s=1.0)
    kinds = [(e.iteration, e.kind) for e in exp.entries]
    assert kinds == [(0, "trial"), (0, "trial"), (0, "preference"), (0, "a_star"),
                     (1, "trial"), (1, "trial"), (1, "automatic"), (1, "a_star")]
    trials = exp.of_kind("trial")
    assert [t.action for t in trials] == [t.action for it in rec.iterations for t in it.trials]
    assert trials[3].status == "fell" and trials[3].summary.mcot is None
    (pref,) = exp.of_kind("preference")
    assert pref.operator == "alice" and pref.winner_actions == [rec.iterations[0].actions[1]]
    assert pref.loser_actions == [rec.iterations[0].actions[0]]
    assert exp.of_kind("automatic")[0].told.failed == [1]
    assert {e.kind for e in exp.entries} <= set(ENTRY_KINDS)


def test_the_posterior_is_the_stored_learners() -> None:
    from services.learner.linecospar import LineCoSparNLP

    rec = make_record()
    post = build_export(rec, now_unix_s=1.0).posterior
    assert post is not None
    ref = LineCoSparNLP.from_state(rec.learner_state).posterior()
    np.testing.assert_allclose(post.actions, ref.actions)
    np.testing.assert_allclose(post.mean, ref.mean)
    np.testing.assert_allclose(np.square(post.std), np.diag(ref.cov), rtol=1e-12)
    assert post.best_index == ref.best_index
    assert post.actions[post.best_index] == rec.iterations[-1].a_star


def test_no_posterior_before_feedback() -> None:
    cfg = ExperimentConfig()
    rec = ExperimentRecord(experiment_id="y", config=cfg, created_at_unix_s=0.0,
                           updated_at_unix_s=0.0,
                           learner_state=make_learner(cfg, ActionSpace.paper_default())
                           .state_dict())
    exp = build_export(rec, now_unix_s=1.0)
    assert exp.posterior is None and exp.entries == []


def test_json_round_trips(tmp_path: Path) -> None:
    exp = build_export(make_record(), now_unix_s=1.0)
    path = tmp_path / "x.json"
    write_export(exp, path, fmt="json")
    assert ExperimentExport.model_validate_json(path.read_text()) == exp


def test_npz_tabulates_every_kind_and_keeps_the_json(tmp_path: Path) -> None:
    exp = build_export(make_record(), now_unix_s=1.0)
    path = tmp_path / "x.npz"
    write_export(exp, path, fmt="npz")
    with np.load(path) as z:
        assert z["trial.action"].shape == (4, 5)
        np.testing.assert_allclose(z["trial.summary.mean_forward_velocity_mps"],
                                   [0.4, 0.5, 0.4, 0.5])
        mcot = z["trial.summary.mcot"]
        assert mcot[:3].tolist() == [0.2, 0.2, 0.2] and math.isnan(mcot[3])
        assert z["trial.slot"].tolist() == ["A", "B", "A", "B"]
        assert z["preference.operator"].tolist() == ["alice"]
        assert json.loads(z["preference.pairs"][0]) == [{"winner": "B", "loser": "A"}]
        assert z["a_star.action"].shape == (2, 5)
        assert z["posterior.mean"].shape == z["posterior.std"].shape
        assert ExperimentExport.model_validate_json(str(z["export_json"])) == exp
    assert set(export_columns(exp)) >= {"automatic.told.failed", "trial.summary.walked"}


def test_an_unknown_format_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--format"):
        write_export(build_export(make_record(), now_unix_s=1.0), tmp_path / "x", fmt="csv")


def _gait(action: list[float]) -> GaitResult:
    """A well-formed solved gait (test data; no solver involved)."""
    return GaitResult(
        model_id="m", options_hash="h", action=action, success=True, status="Solve_Succeeded",
        message="", iterations=10, wall_time_s=1.5, max_violation=1e-9,
        alpha=[[0.1 * k] * 6 for k in range(4)], step_time_s=0.7, theta_plus=-0.1,
        theta_minus=0.1, x0=[0.0] * 14,
        essential=EssentialValues(velocity_mps=action[0], clearance_tau=action[1],
                                  min_clearance_m=action[2], impact_velocity_mps=action[3],
                                  step_length_m=action[4]),
        mcot=0.3, peak_torque_nm=50.0, min_normal_force_n=20.0, max_friction_ratio=0.2)


def test_each_cached_gait_comes_once_before_its_first_trial(tmp_path: Path) -> None:
    rec = make_record()
    ids = gait_ids(rec)
    assert ids == ["g0A", "g0B", "g1A", "g1B"]
    gaits = {"g0B": _gait(rec.iterations[0].actions[1]),
             "g1A": _gait(rec.iterations[1].actions[0])}
    exp = build_export(rec, now_unix_s=1.0, gaits=gaits)
    kinds = [e.kind for e in exp.entries]
    assert kinds[:4] == ["trial", "gait", "trial", "preference"]
    assert kinds[5:7] == ["gait", "trial"]
    g = exp.of_kind("gait")
    assert [e.gait_id for e in g] == ["g0B", "g1A"]
    assert g[0].alpha == gaits["g0B"].alpha and g[0].certified is None
    path = tmp_path / "g.npz"
    write_export(exp, path, fmt="npz")
    with np.load(path) as z:
        assert z["gait.x0"].shape == (2, 14) and z["gait.mcot"].tolist() == [0.3, 0.3]


def test_labels_suggestions_and_undos_are_entries_and_npz_columns(tmp_path: Path) -> None:
    from shared.schemas.experiment import FeedbackEntry, UndoEntry

    rec = make_record()
    a = rec.iterations[0].trials[1].action
    nb = [a[0] + 0.05, *a[1:]]
    undone_pref = Preference(experiment_id="x", iteration=1, operator="bob",
                             pairs=[PreferencePair(winner="A", loser="B")])
    rec = rec.model_copy(update={
        "feedback": [
            FeedbackEntry(kind="label", message_id="l1", operator="alice",
                          received_at_unix_s=45.0, iteration=0, slot="B", action=a, level=4),
            FeedbackEntry(kind="suggestion", message_id="s1", operator="alice",
                          received_at_unix_s=46.0, iteration=0, slot="B", action=a,
                          dimension="velocity_mps", direction=1, neighbour=nb,
                          undone_by="u2"),
        ],
        "undos": [
            UndoEntry(message_id="u1", operator="bob", reason="misclick",
                      received_at_unix_s=150.0, undone_message_id=undone_pref.message_id,
                      undone_iteration=1, undone_preference=undone_pref,
                      archived_iterations=[2]),
            UndoEntry(message_id="u2", operator="alice", received_at_unix_s=160.0,
                      undone_kind="suggestion", undone_message_id="s1", undone_iteration=0),
        ],
    })
    exp = build_export(rec, now_unix_s=1.0)
    kinds = [e.kind for e in exp.entries]
    assert kinds.index("label") < kinds.index("preference")  # within iteration 0, before it
    (lab,) = exp.of_kind("label")
    assert (lab.level, lab.slot, lab.operator, lab.undone_by) == (4, "B", "alice", None)
    (sug,) = exp.of_kind("suggestion")
    assert (sug.dimension, sug.direction, sug.neighbour, sug.undone_by) == (
        "velocity_mps", 1, nb, "u2")
    u1, u2 = exp.of_kind("undo")
    assert (u1.operator, u1.reason, u1.undone_kind, u1.archived_iterations) == (
        "bob", "misclick", "preference", [2])
    assert [(p.winner, p.loser) for p in u1.undone_pairs] == [("A", "B")]
    assert (u2.undone_kind, u2.undone_message_id) == ("suggestion", "s1")
    path = tmp_path / "x.npz"
    write_export(exp, path, fmt="npz")
    with np.load(path) as z:
        assert z["label.level"].tolist() == [4.0]
        assert z["suggestion.neighbour"].shape == (1, 5)
        assert z["undo.operator"].tolist() == ["bob", "alice"]
        assert ExperimentExport.model_validate_json(str(z["export_json"])) == exp
