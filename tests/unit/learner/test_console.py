"""The console's pure parts (:mod:`services.learner.console`): the key map, the message a key
press sends, the lines that show acknowledgements and rejections, the slot table and the
telemetry strip; and the Textual app headless (Textual's ``run_test``) over an in-memory link.
The console against a real stack, under tmux, is ``tests/integration/test_console.py``."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from services.learner.console import (
    KEYS,
    SLOT_KEYS,
    ConsoleModel,
    TelemetryStrip,
    build_app,
    describe_ack,
    header_text,
    help_text,
    preference_for,
    slot_rows,
)
from shared.errors import InputError
from shared.schemas.bridge import TelemetryBatch, TrialSummary
from shared.schemas.experiment import (
    ExperimentError,
    ExperimentState,
    Preference,
    PreferenceAck,
    PreferencePair,
    SlotState,
)

ACTION = [0.5, 0.5, 0.17, -0.4, 0.35]


def state(phase: str = "awaiting_preference", judge: tuple[str, ...] = ("A", "B", "C"),
          n: int = 3) -> ExperimentState:
    return ExperimentState(
        experiment_id="e1", iteration=2, phase=phase,  # type: ignore[arg-type]
        slots=[SlotState(slot=s, action=ACTION, status="walked", trial_id=f"t-{s}",
                         steps_taken=4, mean_forward_velocity_mps=0.5, mcot=0.2)
               for s in "ABCDEFG"[:n]],
        judge=list(judge), preference_key="gaitpref/experiments/e1/preference",
        iterations_done=2, max_iterations=5, t_unix_s=10.0)


def test_the_key_map_has_one_action_per_key_and_the_help_names_them() -> None:
    names = [k.key for k in KEYS]
    assert len(names) == len(set(names))
    assert {"equals_sign", "space", "question_mark", "q"} <= set(names)
    assert "q" not in SLOT_KEYS and "u" not in SLOT_KEYS  # q quits; u is kept for undo
    (estop,) = [k for k in KEYS if k.key == "space"]
    assert estop.priority and estop.action == "estop"
    text = help_text()
    for words in ("a ... p", "no preference", "emergency stop", "leave the console"):
        assert words in text


def test_a_slot_key_prefers_that_slot_to_every_other_gait_to_judge() -> None:
    pref = preference_for(state(), "B", operator="alice")
    assert [(p.winner, p.loser) for p in pref.pairs] == [("B", "A"), ("B", "C")]
    assert pref.iteration == 2 and pref.experiment_id == "e1" and pref.operator == "alice"
    # only the gaits to judge: a gait that fell is no loser
    pref = preference_for(state(judge=("A", "C")), "C")
    assert [(p.winner, p.loser) for p in pref.pairs] == [("C", "A")]
    # a slot outside the prompt is still sent (the service rejects it with its reason)
    pref = preference_for(state(n=2, judge=("A", "B")), "D")
    assert [p.loser for p in pref.pairs] == ["A", "B"]
    assert preference_for(state(), None).no_preference


def test_a_key_with_nothing_to_send_says_why() -> None:
    with pytest.raises(InputError, match="state: no state"):
        preference_for(None, "A")
    with pytest.raises(InputError, match="slot: gait A has no other gait"):
        preference_for(state(phase="running", judge=(), n=1), "A")


def test_acks_and_rejections_read_as_one_line() -> None:
    pref = Preference(experiment_id="e1", iteration=2,
                      pairs=[PreferencePair(winner="B", loser="A")])
    ok = PreferenceAck(experiment_id="e1", message_id=pref.message_id, iteration=2,
                       accepted=True, a_star=ACTION, t_unix_s=1.0)
    assert describe_ack(ok, pref) == (
        "ack: iteration 2: B>A accepted. a* = [0.5, 0.5, 0.17, -0.4, 0.35]")
    dup = ok.model_copy(update={"duplicate": True})
    assert "already applied" in describe_ack(dup, pref)
    err = ExperimentError(experiment_id="e1", key_expr="k", field="iteration",
                          problem="iteration 2 is told", fix="answer iteration 3",
                          t_unix_s=1.0)
    bad = PreferenceAck(experiment_id="e1", message_id=pref.message_id, iteration=2,
                        accepted=False, error=err, t_unix_s=1.0)
    assert describe_ack(bad, pref) == ("rejected: iteration 2: B>A: iteration: iteration 2 is "
                                       "told. Fix: answer iteration 3")


def test_the_table_prefers_the_bridges_summary_and_the_header_shows_the_prompt() -> None:
    model = ConsoleModel("e1", "r1")
    assert slot_rows(model) == [] and "waiting for its state" in header_text(model)
    model.on_state(state(judge=("A", "B")))
    model.on_summary(TrialSummary(
        robot_id="r1", model_id="m", trial_id="t-A", outcome="completed", walked=True,
        fell=False, steps_taken=4, duration_s=2.0, mean_forward_velocity_mps=0.512,
        mcot=0.123, tracking_error_rms_rad=0.0123, peak_impact_velocity_mps=0.345,
        frames_received=100, frames_lost=0))
    rows = slot_rows(model)
    assert [r.slot for r in rows] == ["A", "B", "C"]
    a, b, c = rows
    assert (a.walked, a.velocity_mps, a.mcot, a.tracking_rad, a.impact_mps) == (
        "yes", "0.512", "0.123", "0.0123", "0.345")
    assert (b.velocity_mps, b.tracking_rad, b.certificate) == ("0.500", "-", "-")
    assert a.judge and b.judge and not c.judge
    head = header_text(model)
    assert "iteration 2" in head and "awaiting_preference" in head and "told 2/5" in head
    assert "JUDGE: A vs B: press a/b" in head
    # an older state never replaces a newer one
    model.on_state(state(phase="running").model_copy(update={"t_unix_s": 1.0}))
    assert "awaiting_preference" in header_text(model)


def test_the_strip_keeps_one_point_per_batch_of_the_last_trial() -> None:
    def batch(tid: str, pitch: float, n: int = 10) -> TelemetryBatch:
        q = np.zeros((n, 7))
        q[:, 1], q[:, 2] = 1.0, pitch
        u = np.zeros((n, 4), dtype=np.float32)
        u[:, 2] = -7.0
        z = np.zeros(n, dtype=np.float32)
        t = np.arange(n, dtype=np.float64) * 1e-3
        return TelemetryBatch(trial_id=tid, seq0=0, t_s=t, q=q, v=q, u_nm=u, tau=z,
                              belt_mps=z, push_n=z,
                              stance=np.zeros(n, np.uint8), events=np.zeros(n, np.uint8))

    strip = TelemetryStrip()
    strip.add(batch("t1", 0.1), torso_length_m=0.5)
    strip.add(batch("t1", 0.2), torso_length_m=0.5)
    assert list(strip.pitch_rad) == pytest.approx([0.1, 0.2])
    assert list(strip.hip_height_m) == pytest.approx([1 - 0.5 * np.cos(0.1),
                                                      1 - 0.5 * np.cos(0.2)])
    assert list(strip.torque_nm) == [7.0, 7.0] and strip.frames == 20
    strip.add(batch("t2", 0.3), torso_length_m=0.5)  # a new trial restarts the strip
    assert strip.trial_id == "t2" and list(strip.pitch_rad) == pytest.approx([0.3])


class MemoryLink:
    """The app's link without a network: the state is given, answers are acked in memory."""

    def __init__(self, model: ConsoleModel, *, accept: bool = True) -> None:
        self.model = model
        self.accept = accept
        self.sent: list[Preference] = []
        self.estops: list[str] = []

    def query_state(self, *, timeout_s: float) -> ExperimentState:
        st = state(judge=("A", "B"), n=2)
        self.model.on_state(st)
        return st

    def prefer(self, pref: Preference, *, timeout_s: float) -> PreferenceAck:
        self.sent.append(pref)
        return PreferenceAck(experiment_id="e1", message_id=pref.message_id, iteration=2,
                             accepted=True, t_unix_s=1.0)

    def estop(self, reason: str) -> str:
        self.estops.append(reason)
        return "gaitpref/robots/r1/estop"


def test_the_app_sends_a_key_press_and_shows_the_ack() -> None:
    model = ConsoleModel("e1", "r1")
    link = MemoryLink(model)
    app: Any = build_app(link, operator="alice", refresh_s=0.05)

    async def drive() -> None:
        async with app.run_test(size=(160, 48)) as pilot:
            await pilot.pause(0.3)
            await pilot.press("b")
            for _ in range(40):
                await pilot.pause(0.05)
                if any("accepted" in line for line in model.feedback):
                    break
            await pilot.press("question_mark")
            await pilot.press("space")
            await pilot.pause(0.2)
            assert app.query_one("#help").has_class("shown")

    asyncio.run(drive())
    assert [(p.winner, p.loser) for p in link.sent[0].pairs] == [("B", "A")]
    assert link.sent[0].operator == "alice"
    assert link.estops == ["operator console (alice)"]
    lines = "\n".join(model.feedback)
    assert "ack: iteration 2: B>A accepted." in lines
    assert "EMERGENCY STOP sent on gaitpref/robots/r1/estop" in lines


def test_the_certificate_column_reads_the_verdict_when_the_state_carries_it() -> None:
    from types import SimpleNamespace

    from services.learner.console import _certificate

    assert _certificate(state().slots[0]) == "-"  # today's SlotState carries no certificate
    assert _certificate(SimpleNamespace(certified=True)) == "passed"  # type: ignore[arg-type]
    failed = SimpleNamespace(certified=False, certificate_failures=["min_normal_force_n: 2 N"])
    assert _certificate(failed) == "FAILED: min_normal_force_n: 2 N"  # type: ignore[arg-type]
    long = SimpleNamespace(certified=False, certificate_failures=[
        "no certificate (solved with SolverOptions.certify=False or not converged)", "x"])
    cell = _certificate(long)  # type: ignore[arg-type]
    assert cell == "FAILED: no certificate (solve... (+1)" and len(cell) <= 40


def walked_summary(trial_id: str, *, walked: bool = True) -> TrialSummary:
    return TrialSummary(
        robot_id="r1", model_id="m", trial_id=trial_id,
        outcome="completed" if walked else "fell", walked=walked, fell=not walked,
        steps_taken=4, duration_s=3.0, mean_forward_velocity_mps=0.5, mcot=0.2,
        tracking_error_rms_rad=0.01, peak_impact_velocity_mps=0.4, frames_received=10,
        frames_lost=0)


def test_labels_and_suggestions_name_the_gait_just_walked() -> None:
    from services.learner.console import gait_just_walked, label_for, suggestion_for, undo_for

    model = ConsoleModel("e1", "r1")
    with pytest.raises(InputError, match="gait: no gait has walked"):
        label_for(model, 3)
    model.on_summary(walked_summary("e1-i1-B-a0-00ff00ff00ff00ff"))
    model.on_summary(walked_summary("e1-i2-A-a1-0123456789abcdef"))
    model.on_summary(walked_summary("e1-i2-B-a0-0123456789abcdef", walked=False))  # fell
    model.on_summary(walked_summary("other-i9-A-a0-0123456789abcdef"))  # another experiment
    assert gait_just_walked(model) == (2, "A")
    lab = label_for(model, 4, operator="alice")
    assert (lab.iteration, lab.slot, lab.level, lab.operator) == (2, "A", 4, "alice")
    assert model.dimension_name == "velocity_mps"
    assert model.next_dimension() == "clearance_tau"
    sug = suggestion_for(model, -1)
    assert (sug.iteration, sug.slot, sug.dimension, sug.direction) == (2, "A",
                                                                      "clearance_tau", -1)
    for _ in range(4):
        model.next_dimension()
    assert model.dimension_name == "velocity_mps"  # cycles
    assert undo_for(model, operator="alice").iteration is None
    assert "suggest on velocity_mps" in header_text(model) or model.state is None
    text = help_text()
    for words in ("1 ... 5", "undo the last answer", "<-", "->", "tab"):
        assert words in text


def test_the_app_sends_undo_label_and_suggestion_keys() -> None:
    model = ConsoleModel("e1", "r1")
    link = MemoryLink(model)
    sent: list[Any] = []

    def send(msg: Any, *, timeout_s: float) -> PreferenceAck:
        sent.append(msg)
        return PreferenceAck(experiment_id="e1", message_id=msg.message_id, iteration=2,
                             accepted=True, t_unix_s=1.0)

    link.send = send  # type: ignore[attr-defined]
    model.on_summary(walked_summary("e1-i2-B-a0-0123456789abcdef"))
    app: Any = build_app(link, operator="alice", refresh_s=0.05)

    async def drive() -> None:
        async with app.run_test(size=(160, 48)) as pilot:
            await pilot.pause(0.3)
            for key in ("4", "tab", "right", "u"):
                await pilot.press(key)
                for _ in range(40):
                    await pilot.pause(0.05)
                    if key == "tab" or any("accepted" in line for line in
                                           list(model.feedback)[-1:]):
                        break

    asyncio.run(drive())
    kinds = [type(m).__name__ for m in sent]
    assert kinds == ["Label", "Suggestion", "Undo"]
    assert (sent[0].slot, sent[0].level, sent[0].operator) == ("B", 4, "alice")
    assert (sent[1].dimension, sent[1].direction) == ("clearance_tau", 1)
    lines = "\n".join(model.feedback)
    assert "ack: undo the last answer accepted." in lines
    assert "suggestions now on clearance_tau" in lines
