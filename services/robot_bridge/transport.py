"""zenoh plumbing shared by the bridge and the simulated robot: config, QoS, payload parsing."""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from pydantic import BaseModel, ValidationError

from services.robot_bridge.settings import ZenohSettings
from shared.schemas.bridge import ErrorReport

if TYPE_CHECKING:
    import zenoh

M = TypeVar("M", bound=BaseModel)

log = logging.getLogger("gaitpref.robot_bridge")


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """A :class:`zenoh.Config` with explicit endpoints and multicast scouting as configured."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(settings.mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    cfg.insert_json5("listen/endpoints", json.dumps(settings.listen))
    cfg.insert_json5("connect/endpoints", json.dumps(settings.connect))
    return cfg


def stop_on_signals(stop: threading.Event) -> None:
    """Make SIGTERM and SIGINT set ``stop`` (a clean shutdown of a service's ``run``).

    Only from the main thread (Python's rule); elsewhere the caller owns shutdown.
    """
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda _sig, _frame: stop.set())


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a zenoh session (close it, or use it in ``with``)."""
    import zenoh

    return zenoh.open(zenoh_config(settings))


def reliable_publisher(
    session: zenoh.Session, key: str, *, urgent: bool = False, command: bool = False
) -> Any:
    """Publisher for commands and state: reliable, congestion control BLOCK (never dropped).

    ``command`` (gait commands) sends express (not batched) at interactive-high priority;
    ``urgent`` (trial control, emergency stop) sends express at real-time priority.
    """
    import zenoh

    if urgent:
        priority = zenoh.Priority.REAL_TIME
    elif command:
        priority = zenoh.Priority.INTERACTIVE_HIGH
    else:
        priority = zenoh.Priority.DATA
    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        priority=priority,
        express=urgent or command,
    )


def telemetry_publisher(session: zenoh.Session, key: str) -> Any:
    """Publisher for telemetry: congestion control DROP, so a slow listener never stalls the
    robot (a dropped batch shows up as a sequence gap at the listener)."""
    import zenoh

    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
        congestion_control=zenoh.CongestionControl.DROP,
        reliability=zenoh.Reliability.RELIABLE,
        priority=zenoh.Priority.DATA_HIGH,
    )


def parse_json(model: type[M], payload: bytes) -> M:
    """Validate a JSON payload against a schema (raises ``ValidationError`` or ``ValueError``)."""
    return model.model_validate_json(payload)


def describe_error(exc: Exception) -> str:
    """One-line reason of a rejected payload."""
    if isinstance(exc, ValidationError):
        parts = []
        for err in exc.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ())) or "<payload>"
            parts.append(f"{loc}: {err.get('msg', '')}")
        more = f" (+{exc.error_count() - 5} more)" if exc.error_count() > 5 else ""
        return "; ".join(parts) + more
    return f"{type(exc).__name__}: {exc}"


def error_report(
    *, robot_id: str, source: Literal["bridge", "robot"], key_expr: str, reason: str,
    payload: bytes = b"", trial_id: str | None = None,
) -> ErrorReport:
    """The :class:`ErrorReport` of a rejected message."""
    return ErrorReport(
        robot_id=robot_id,
        source=source,
        key_expr=key_expr,
        reason=reason,
        trial_id=trial_id,
        payload_excerpt=repr(payload[:200]),
        t_unix_s=time.time(),
    )
