"""The learner's robot client keeps only the results of the trials it started, after it started
them (shared/robot_client.py), over two real zenoh sessions on loopback."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from services.local.harness import loopback_endpoint
from services.robot_bridge.gaits import command_from_released
from shared import keys, released_gaits
from shared.errors import InputError
from shared.robot_client import MAX_ERRORS_KEPT, LinkLostError, RobotClient
from shared.schemas.bridge import ErrorReport, TrialState, TrialSummary
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings

ROBOT = "amber-rc"


@pytest.fixture
def pair() -> Iterator[tuple[Any, RobotClient]]:
    """A session playing the bridge, and the client under test on a second session."""
    endpoint = loopback_endpoint()
    with open_session(ZenohSettings(mode="peer", listen=[endpoint])) as bridge, \
            open_session(ZenohSettings(mode="peer", connect=[endpoint])) as learner, \
            RobotClient(learner, ROBOT) as client:
        time.sleep(0.3)
        yield bridge, client


def _state(tid: str, state: str) -> bytes:
    return TrialState(robot_id=ROBOT, trial_id=tid, state=state).model_dump_json().encode()  # type: ignore[arg-type]


def _summary(tid: str, steps: int) -> bytes:
    return TrialSummary(
        robot_id=ROBOT, model_id="m", trial_id=tid, outcome="completed", walked=True,
        fell=False, steps_taken=steps, duration_s=1.0, mean_forward_velocity_mps=0.4,
        mcot=0.1, tracking_error_rms_rad=0.01, peak_impact_velocity_mps=0.5,
        frames_received=1000, frames_lost=0,
    ).model_dump_json().encode()


def test_early_and_foreign_results_are_dropped(pair: tuple[Any, RobotClient]) -> None:
    bridge, client = pair
    cmd = command_from_released(released_gaits.entry("amber_p", 19), trial_id="t-1", n_steps=5)
    put = bridge.put
    state_key = keys.robot_key(ROBOT, keys.TRIAL_STATE_LEAF)
    summary_key = keys.robot_key(ROBOT, keys.TRIAL_SUMMARY_LEAF)
    # forged in advance: a state and a summary of the trial before its gait was sent
    put(state_key, _state("t-1", "accepted"))
    put(summary_key, _summary("t-1", 999))
    put(state_key, _state("other", "accepted"))  # a trial this client never ran
    time.sleep(0.3)
    assert client.states == [] and client.summaries == []
    client.send_gait(cmd)
    put(summary_key, _summary("t-1", 998))  # after the gait, before the start: still early
    time.sleep(0.3)  # delivered (and dropped) before the start below (it flaked without, in CI)
    put(state_key, _state("t-1", "accepted"))
    assert client.wait_state("t-1", "accepted", timeout_s=5).state == "accepted"
    client.control("start", "t-1")
    put(summary_key, _summary("t-1", 5))
    assert client.wait_summary("t-1", timeout_s=5).steps_taken == 5
    assert [s.steps_taken for s in client.summaries] == [5]
    assert {s.trial_id for s in client.states} == {"t-1"}


def test_start_of_a_trial_it_did_not_send_is_refused(pair: tuple[Any, RobotClient]) -> None:
    _, client = pair
    with pytest.raises(InputError, match="trial_id"):
        client.control("start", "never-sent")


def test_error_reports_are_bounded(pair: tuple[Any, RobotClient]) -> None:
    bridge, client = pair
    key = keys.robot_key(ROBOT, keys.ERRORS_LEAF)
    n = MAX_ERRORS_KEPT + 50
    for k in range(n):
        bridge.put(key, ErrorReport(robot_id=ROBOT, source="bridge", key_expr="x",
                                    reason=f"r{k}", t_unix_s=0.0).model_dump_json())
    client.wait_for(lambda: True if client.errors and client.errors[-1].reason == f"r{n - 1}"
                    else None, 10)
    assert len(client.errors) == MAX_ERRORS_KEPT
    assert client.errors[0].reason == f"r{n - MAX_ERRORS_KEPT}"


# ---- the link: the bridge's and the robot's liveliness tokens ----------------------------------


def _tokens(session: Any) -> dict[str, Any]:
    return {leaf: session.liveliness().declare_token(keys.robot_key(ROBOT, leaf))
            for leaf in (keys.ALIVE_BRIDGE_LEAF, keys.ALIVE_ROBOT_LEAF)}


def test_a_trial_needs_both_tokens_and_a_lost_one_ends_the_wait_at_once(
    pair: tuple[Any, RobotClient],
) -> None:
    bridge, client = pair
    cmd = command_from_released(released_gaits.entry("amber_p", 19), trial_id="l-1", n_steps=5)
    # no token: refused before anything is sent, naming the missing tokens
    client_link = client.wait_link(timeout_s=0.2)
    assert "alive/bridge" in client_link and "alive/robot" in client_link
    with pytest.raises(LinkLostError, match="alive/bridge") as info:
        client.run_trial(cmd, require_link=True)
    assert info.value.sent is False and "l-1" not in client.sent
    tokens = _tokens(bridge)
    assert client.wait_link(timeout_s=5.0) == ""
    state_key = keys.robot_key(ROBOT, keys.TRIAL_STATE_LEAF)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            client.run_trial(cmd, timeout_s=300.0, require_link=True)
        except BaseException as exc:  # handed to the test thread
            errors.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    client.wait_for(lambda: True if "l-1" in client.sent else None, 5.0)
    bridge.put(state_key, _state("l-1", "accepted"))
    client.wait_for(lambda: True if "l-1" in client.started else None, 5.0)
    t_lost = time.monotonic()
    tokens[keys.ALIVE_BRIDGE_LEAF].undeclare()  # the bridge is gone mid-trial
    thread.join(timeout=10.0)
    waited = time.monotonic() - t_lost
    assert not thread.is_alive() and len(errors) == 1
    err = errors[0]
    assert isinstance(err, LinkLostError) and err.sent and err.trial_id == "l-1"
    assert "alive/bridge" in err.reason and "alive/robot" not in err.reason
    assert waited < 2.0  # not the 300 s trial timeout
    assert client.link_losses == 1
    tokens[keys.ALIVE_ROBOT_LEAF].undeclare()


def test_a_watchdog_summary_with_a_lost_robot_token_is_a_lost_link(
    pair: tuple[Any, RobotClient],
) -> None:
    bridge, client = pair
    tokens = _tokens(bridge)
    assert client.wait_link(timeout_s=5.0) == ""
    client.adopt("w-1")
    aborted = TrialSummary.model_validate_json(_summary("w-1", 2)).model_copy(update={
        "outcome": "watchdog", "walked": False, "reason": "telemetry stopped for 0.6 s"})
    bridge.put(keys.robot_key(ROBOT, keys.TRIAL_SUMMARY_LEAF), aborted.model_dump_json())
    client.wait_for(lambda: True if client.summaries else None, 5.0)
    # the summary is there before the token's loss (they travel apart): the loss that follows
    # within WATCHDOG_SETTLE_S makes it a lost link, not a trial that failed
    errors: list[BaseException] = []

    def wait() -> None:
        try:
            client.wait_summary("w-1", timeout_s=5.0, require_link=True)
        except BaseException as exc:  # handed to the test thread
            errors.append(exc)

    thread = threading.Thread(target=wait)
    thread.start()
    tokens[keys.ALIVE_ROBOT_LEAF].undeclare()
    thread.join(timeout=5.0)
    assert len(errors) == 1 and isinstance(errors[0], LinkLostError), errors
    assert "alive/robot" in errors[0].reason and "telemetry stopped" in errors[0].reason
    # the same summary, link or not, is just a summary without require_link
    assert client.wait_summary("w-1", timeout_s=5.0).outcome == "watchdog"
    tokens[keys.ALIVE_BRIDGE_LEAF].undeclare()
