"""Print (or write) the JSON schema of every bridge payload, keyed by its ``schema_name``.

``python -m services.robot_bridge.schema_dump [out.json]`` or ``gaitpref bridge-schemas``. The
README's protocol section refers to this output; telemetry is binary and documented in
:mod:`shared.schemas.bridge`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from shared import keys
from shared.schemas.bridge import JSON_SCHEMAS

#: Which leaf carries which payload (the key table of the README).
KEY_PAYLOADS: dict[str, str] = {
    keys.GAIT_LEAF: "gaitpref.gait_command",
    keys.CONTROL_LEAF: "gaitpref.trial_control",
    keys.ESTOP_LEAF: "gaitpref.trial_control (command estop only)",
    keys.TRIAL_STATE_LEAF: "gaitpref.trial_state",
    keys.TRIAL_SUMMARY_LEAF: "gaitpref.trial_summary",
    keys.TRIAL_QUERY_LEAF: "gaitpref.trial_query (query payload, learner only) -> "
                           "gaitpref.trial_query_reply",
    keys.ERRORS_LEAF: "gaitpref.error",
    keys.ROBOT_GAIT_LEAF: "gaitpref.gait_command",
    keys.ROBOT_CONTROL_LEAF: "gaitpref.trial_control",
    keys.ROBOT_HEARTBEAT_LEAF: "gaitpref.bridge_heartbeat",
    keys.ROBOT_TELEMETRY_LEAF: "gaitpref.telemetry/1 (binary, see shared/schemas/bridge.py)",
    keys.ROBOT_STATUS_LEAF: "gaitpref.robot_status",
    keys.ROBOT_INFO_LEAF: "gaitpref.robot_info (queryable reply)",
    keys.ALIVE_ROBOT_LEAF: "liveliness token (no payload)",
    keys.ALIVE_BRIDGE_LEAF: "liveliness token (no payload)",
}


def schemas() -> dict[str, Any]:
    """``{"keys": {key expression: payload}, "schemas": {schema_name: JSON schema}}``."""
    out: dict[str, Any] = {}
    for model in JSON_SCHEMAS:
        schema = model.model_json_schema()
        out[schema["properties"]["schema_name"]["const"]] = schema
    key_table = {
        keys.robot_key("<robot_id>", leaf): payload
        for leaf, payload in KEY_PAYLOADS.items()
    }
    return {"keys": key_table, "schemas": out}


def main(argv: list[str] | None = None) -> None:
    """Write the schemas to the path in ``argv[0]``, or print them.

    Raises:
        InputError: the path cannot be written.
    """
    from shared.errors import InputError

    args = sys.argv[1:] if argv is None else argv
    text = json.dumps(schemas(), indent=2, sort_keys=True)
    if args:
        try:
            Path(args[0]).write_text(text + "\n")
        except OSError as exc:
            raise InputError("out", f"cannot write {args[0]} ({exc.strerror})",
                             "pass a path in an existing, writable folder") from None
    else:
        print(text)


if __name__ == "__main__":
    from shared.cli import run_guarded

    sys.exit(int(run_guarded(main)))
