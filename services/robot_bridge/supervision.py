"""The robot-side watchdog: a trial runs only while the bridge visibly supervises it.

The bridge publishes a :class:`~shared.schemas.bridge.BridgeHeartbeat` for the running trial on
``robot/heartbeat`` every ``BridgeSettings.heartbeat_period_s`` (0.1 s) and holds the
liveliness token ``alive/bridge``. The controller stops the trial, through the same path as an
emergency stop (status ``estopped`` with a ``watchdog: ...`` reason), as soon as

* the bridge's liveliness token disappears (bridge process or its session gone), or
* no heartbeat for the trial arrived for ``SimRobotSettings.supervision_timeout_s`` (0.3 s: three
  heartbeat periods, so one lost or late heartbeat is tolerated; a hung or partitioned bridge).

This is pure bookkeeping with the time passed in (no clock, no I/O), so it is tested with a fake
clock; :class:`services.robot_bridge.sim_robot.SimRobot` feeds it from its zenoh handlers and
asks it once per control period.
"""

from __future__ import annotations

import threading


class SupervisionWatchdog:
    """Tracks the bridge's heartbeats and liveliness for the trial being run.

    Args:
        timeout_s: longest silence of the heartbeats of the running trial [s].
    """

    def __init__(self, *, timeout_s: float) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._trial_id: str | None = None
        self._last_beat: float = 0.0
        self._bridge_alive = False
        self._bridge_lost_during_trial = False
        self.heartbeats = 0

    @property
    def bridge_alive(self) -> bool:
        """The bridge's liveliness token is present."""
        return self._bridge_alive

    def set_bridge_alive(self, alive: bool) -> None:
        """The bridge's liveliness token appeared (``True``) or disappeared (``False``)."""
        with self._lock:
            self._bridge_alive = alive
            if not alive and self._trial_id is not None:
                self._bridge_lost_during_trial = True

    def arm(self, trial_id: str, now: float) -> None:
        """A trial starts at ``now`` [s]: its first heartbeat is due within ``timeout_s``."""
        with self._lock:
            self._trial_id = trial_id
            self._last_beat = now
            self._bridge_lost_during_trial = not self._bridge_alive
            self.heartbeats = 0

    def disarm(self) -> None:
        """The trial ended: heartbeats are no longer expected."""
        with self._lock:
            self._trial_id = None
            self._bridge_lost_during_trial = False

    def beat(self, trial_id: str, now: float) -> bool:
        """A heartbeat for ``trial_id`` arrived at ``now`` [s]; ``False`` if it is not for the
        trial being run (ignored)."""
        with self._lock:
            if self._trial_id is None or trial_id != self._trial_id:
                return False
            self._last_beat = now
            self.heartbeats += 1
            return True

    def check(self, now: float) -> str | None:
        """Why the running trial must stop at ``now`` [s], or ``None`` while it is supervised."""
        with self._lock:
            if self._trial_id is None:
                return None
            if self._bridge_lost_during_trial:
                return "watchdog: the bridge's liveliness token disappeared (bridge gone)"
            silence = now - self._last_beat
            if silence > self.timeout_s:
                return (
                    f"watchdog: no bridge heartbeat for {silence:.3f} s "
                    f"(> {self.timeout_s} s)"
                )
            return None
