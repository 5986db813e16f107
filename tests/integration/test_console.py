"""``gaitpref operate`` for real: the console in a tmux pane (160 x 48) against a running
embedded stack (a real redis-server, a Celery worker, the bridge's zenoh router with the
simulated robot, the experiment service in a thread), driven by ``send-keys`` and read by
``capture-pane``.

One walk through an operator's seat (the console opened before the experiment starts): the
console shows the prompt with both gaits' trial summaries and the last trial's telemetry; a key
for a slot that is not in the prompt is rejected by the service with its reason; ``space``
stops the robot (its ``estopped`` status is shown); ``?`` shows the help; the key of the
winner is acknowledged and is the preference in the stored record (with the operator's name);
``q`` quits and saves an SVG screenshot. The tmux server (a
private socket) and the console are stopped by pid at the end.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from services.learner.experiment_settings import ExperimentSettings
from services.learner.experiment_store import ExperimentStore
from services.local.harness import (
    CLI_MODULE,
    REPO_ROOT,
    EmbeddedRobot,
    ExperimentServiceThread,
    wait_record,
)
from services.optimizer_worker.settings import OptimizerClientSettings
from shared.action_space import ActionSpace
from shared.redis_client import RedisSettings
from shared.schemas.experiment import ExperimentRecord
from shared.schemas.gait import SolverOptions
from shared.zenoh_settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(300)]

#: Cheap gaits: 10 nodes, no certificate, no Poincare map (run under the test's override).
CHEAP = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False, poincare_stability=False)
#: Copy the screen capture and the SVG to this directory (``docs/`` for the README).
CAPTURE_ENV = "GAITPREF_CONSOLE_CAPTURE_DIR"


class Tmux:
    """A tmux server on a private socket with one detached session running ``command``."""

    def __init__(self, socket: Path, command: str, *, width: int = 160, height: int = 48
                 ) -> None:
        if shutil.which("tmux") is None:
            pytest.skip("tmux is not installed (apt-get install tmux)")
        self.socket = socket
        self.tmux("new-session", "-d", "-x", str(width), "-y", str(height), "-s", "console",
                  command)
        self.server_pid = int(self.tmux("display-message", "-p", "-t", "console", "#{pid}"))
        self.pane_pid = int(self.tmux("display-message", "-p", "-t", "console",
                                      "#{pane_pid}"))

    def tmux(self, *args: str) -> str:
        out = subprocess.run(["tmux", "-S", str(self.socket), *args], capture_output=True,
                             text=True, timeout=30)
        if out.returncode != 0:
            raise RuntimeError(f"tmux {args}: {out.stderr}")
        return out.stdout.strip()

    def send(self, *keys: str) -> None:
        self.tmux("send-keys", "-t", "console", *keys)

    def screen(self) -> str:
        text = self.tmux("capture-pane", "-p", "-t", "console")
        (self.socket.parent / "screen.txt").write_text(text + "\n")  # the last, for failures
        return text

    def wait_screen(self, predicate: Callable[[str], bool], *, timeout_s: float = 60.0,
                    what: str = "") -> str:
        deadline = time.monotonic() + timeout_s
        text = ""
        while time.monotonic() < deadline:
            try:
                text = self.screen()
            except RuntimeError:  # the pane ended
                break
            if predicate(text):
                return text
            time.sleep(0.2)
        raise AssertionError(f"screen never showed {what} in {timeout_s} s; last screen:\n"
                             f"{text}")

    def stop(self) -> None:
        """The console's process group, then the tmux server, by pid."""
        for pid in (self.pane_pid, self.server_pid):
            _kill(pid, group=pid == self.pane_pid)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _kill(pid: int, *, group: bool) -> None:
    sender = os.killpg if group else os.kill
    for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        if not _alive(pid):
            return
        try:
            sender(pid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and _alive(pid):
            time.sleep(0.05)


@pytest.fixture(scope="module")
def worker(redis_server: str, module_worker_factory: Callable[..., Any]) -> Any:
    return module_worker_factory(redis_server, concurrency=1, solver_options=CHEAP)


@pytest.fixture(scope="module")
def robot() -> Iterator[EmbeddedRobot]:
    with EmbeddedRobot.running(robot_id="amber-console") as rig:
        yield rig


def prompt_with_two(rec: ExperimentRecord) -> bool:
    cur = rec.current
    return (cur is not None and cur.phase == "awaiting_preference"
            and sum(t.walked for t in cur.trials) >= 2)


def test_the_console_answers_stops_and_shows_acks(
    redis_server: str, worker: Any, robot: EmbeddedRobot, tmp_path: Path
) -> None:
    eid = f"console-{os.getpid()}"
    rs = RedisSettings(url=redis_server)
    settings = ExperimentSettings(
        experiment_id=eid, redis=rs,
        optimizer=OptimizerClientSettings(redis=rs, solver_options=CHEAP),
        zenoh=ZenohSettings.client([robot.endpoint]), robot_id=robot.robot_id,
        trial_steps=4, max_iterations=4, presolve_next=False, random_seed=0,
        allow_uncertified_gaits=True, uncertified_override_by="console-test",
        require_durable_store=False,
    )
    store = ExperimentStore.from_url(redis_server)
    svg = tmp_path / "console.svg"
    exit_file = tmp_path / "exit"
    command = (f"cd {REPO_ROOT} && unset COLUMNS LINES && "  # pytest's COLUMNS: 80 wide
               "OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 "
               f"GAITPREF_EXPERIMENT_REQUIRE_DURABLE_STORE=false "
               f"{sys.executable} -m {CLI_MODULE} operate --experiment {eid} "
               f"--connect {robot.endpoint} --robot-id {robot.robot_id} --operator alice "
               f"--screenshot {svg}; echo $? > {exit_file}; sleep 120")  # a crash stays on screen
    # the operator opens the console first: it sees every trial's summary and telemetry live
    tmux = Tmux(tmp_path / "tmux.sock", command)
    try:
        tmux.wait_screen(lambda s: "waiting for its state" in s, what="the console's start")
        with ExperimentServiceThread(settings):
            # the prompt: both gaits walked, their summaries and the last trial's telemetry
            rec = wait_record(store, eid, prompt_with_two, timeout_s=180.0)
            cur = rec.current
            assert cur is not None
            walked = [t.slot for t in cur.trials if t.walked]
            screen = tmux.wait_screen(lambda s: "JUDGE:" in s and "telemetry last trial" in s,
                                      what="the prompt and the telemetry strip")
            assert f"iteration {cur.iteration}" in screen
            assert "awaiting_preference" in screen
            for t in cur.trials:
                assert t.summary is not None
                assert f"{t.summary.mean_forward_velocity_mps:.3f}" in screen
                assert f"{t.summary.tracking_error_rms_rad:.4f}" in screen
                assert f"{t.summary.peak_impact_velocity_mps:.3f}" in screen
            for label in ("pitch [rad]", "hip height [m]", "|torque| [N m]"):
                assert label in screen
            # a slot that is not in the prompt: the service's rejection with its reason
            unknown = "C" if cur.trials[-1].slot == "B" else "Z"
            tmux.send(unknown.lower())
            screen = tmux.wait_screen(lambda s: "rejected:" in s, what="the rejection")
            rejection = next(line for line in screen.splitlines() if "rejected:" in line)
            assert f"{unknown}>" in rejection and "Fix" in screen
            # estop: always live; the robot's answer is shown
            tmux.send("Space")
            tmux.wait_screen(lambda s: "EMERGENCY STOP sent" in s and "emergency-stopped" in s,
                             what="the emergency stop and the robot's estopped status")
            # the help (the screen of docs/console.txt)
            tmux.send("?")
            screen = tmux.wait_screen(lambda s: "no preference between the gaits" in s,
                                      what="the help")
            (tmp_path / "console.txt").write_text(screen.rstrip() + "\n")
            # a label of the gait just walked, a suggestion on it, and the suggestion undone:
            # each acknowledged on screen, all three in the record with their operator
            dimension = ActionSpace.paper_default().names[0]  # the header's "suggest on"
            tmux.send("4")
            tmux.wait_screen(lambda s: re.search(r"ack: label 4 for gait \w .* accepted", s)
                             is not None, what="the label's ack")
            tmux.send("Right")
            tmux.wait_screen(lambda s: re.search(rf"ack: suggestion: .* more {dimension} "
                                                 "accepted", s) is not None,
                             what="the suggestion's ack")
            tmux.send("u")
            tmux.wait_screen(lambda s: "ack: undo the last answer accepted" in s,
                             what="the undo's ack")
            fed = wait_record(store, eid, lambda r: len(r.undos) == 1)
            label, suggestion = fed.feedback
            assert (label.kind, label.level, label.operator) == ("label", 4, "alice")
            assert label.undone_by is None and label.slot in walked
            assert suggestion.kind == "suggestion" and suggestion.direction == 1
            assert suggestion.dimension == dimension
            undo = fed.undos[0]
            assert undo.operator == "alice" and undo.undone_kind == "suggestion"
            assert suggestion.undone_by == undo.message_id
            # the answer: acknowledged on screen, stored as this operator's preference
            winner = walked[-1]
            tmux.send(winner.lower())
            tmux.wait_screen(lambda s: re.search(rf"ack: iteration {cur.iteration}: {winner}>"
                                                 ".* accepted", s) is not None,
                             what="the acknowledgement")
            told = wait_record(store, eid, lambda r: r.iterations[cur.iteration].phase == "told")
            pref = told.iterations[cur.iteration].preference
            assert pref is not None and pref.operator == "alice"
            assert [(p.winner, p.loser) for p in pref.pairs] == [
                (winner, s) for s in walked if s != winner]
            assert pref.reason == "operator console"
            # quit (the SVG of docs/console.svg)
            tmux.send("q")
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not exit_file.exists():
                time.sleep(0.1)
            assert exit_file.exists(), tmux.screen()
            assert exit_file.read_text().strip() == "0", tmux.screen()
            assert svg.exists() and "<svg" in svg.read_text()[:2000]
            if os.environ.get(CAPTURE_ENV):  # the README's capture (docs/console.*)
                out = Path(os.environ[CAPTURE_ENV])
                shutil.copy(tmp_path / "console.txt", out / "console.txt")
                shutil.copy(svg, out / "console.svg")
    finally:
        tmux.stop()
    assert not _alive(tmux.pane_pid) and not _alive(tmux.server_pid)
