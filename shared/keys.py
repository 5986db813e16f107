"""Every zenoh key expression and every Celery queue / Redis key prefix, in one place."""

from __future__ import annotations

# ---- Celery / Redis (optimizer workers, gait cache) ----------------------------------------
SOLVE_QUEUE = "gaitpref.solve"
#: Registered name of the one optimizer task; clients publish it by name (Celery ``send_task``).
SOLVE_TASK_NAME = "gaitpref.solve_gait"
CACHE_PREFIX = "gaitpref:gait"
#: kombu's priority lists of the solve queue (broker transport option ``priority_steps``, the
#: same on every client and worker): ``gaitpref.solve`` for step 0 and
#: ``gaitpref.solve\x06\x16<step>`` for the others. A worker's BRPOP names every step of every
#: queue it consumes, steps first, so it always pops the lowest non-empty step: on Redis a
#: LOWER number is served FIRST (the reverse of AMQP's priorities).
SOLVE_PRIORITY_STEPS = (0, 3, 6, 9)
#: Priority of a real solve (a batch the robot waits for): served before any speculative one.
SOLVE_PRIORITY = 0
#: Priority of a speculative pre-solve (the next batch of an answer not given yet).
SPECULATIVE_SOLVE_PRIORITY = 9
#: Redis (broker database): ``gaitpref.solve.cancel:<task id>`` = a solve task's cooperative
#: cancel flag (set with a TTL by ``BatchHandle.cancel``), read by the running solve between
#: IPOPT iterations (:mod:`services.optimizer_worker.tasks`).
SOLVE_CANCEL_PREFIX = "gaitpref.solve.cancel"
#: Redis (broker database): ``gaitpref.solve.wanted:<gait cache id>`` = the set of task ids
#: submitted for that gait and not cancelled. A cancelled solve stops only when no other task
#: still wants its gait (a real request for the same action is served by that solve).
SOLVE_WANTED_PREFIX = "gaitpref.solve.wanted"
#: Lifetime of cancel flags and wanted sets [s] (far longer than any solve).
SOLVE_CONTROL_TTL_S = 3600
#: Redis (broker database): ``gaitpref:worker:<node name>`` = a worker main process's heartbeat
#: (wall-clock time, with a TTL; :mod:`services.optimizer_worker.celery_app`), read by the
#: container health check (:mod:`services.local.healthcheck`) instead of a Celery ping.
WORKER_HEARTBEAT_PREFIX = "gaitpref:worker"


def worker_heartbeat_key(node: str) -> str:
    """Redis key ``gaitpref:worker:<node>`` of the heartbeat of the Celery node ``node``
    (``name@host``)."""
    return f"{WORKER_HEARTBEAT_PREFIX}:{node}"


def solve_cancel_key(task_id: str) -> str:
    """Redis key ``gaitpref.solve.cancel:<task_id>``: the cooperative cancel flag of a task."""
    return f"{SOLVE_CANCEL_PREFIX}:{task_id}"


def solve_wanted_key(gait_id: str) -> str:
    """Redis key ``gaitpref.solve.wanted:<gait_id>`` (``gait_id``: the gait-cache id of the
    action, ``GaitCache.key(...).id``): the uncancelled task ids that want that gait."""
    return f"{SOLVE_WANTED_PREFIX}:{gait_id}"


#: Redis (broker database): ``gaitpref.solve.lease:<instance>`` = a live worker's lease (TTL
#: ``WorkerSettings.lease_ttl_s``); ``gaitpref.solve.held:<delivery tag>`` = the instance that
#: received that message. Under ``gaitpref.solve`` (the workers' ACL pattern
#: ``~gaitpref.solve*``, and not ``gaitpref:worker:*``, which counts live workers).
LEASE_PREFIX = "gaitpref.solve.lease"
HELD_PREFIX = "gaitpref.solve.held"


def lease_key(instance: str) -> str:
    """Redis key of the lease of the worker instance ``instance``."""
    return f"{LEASE_PREFIX}:{instance}"


def held_key(delivery_tag: str) -> str:
    """Redis key naming the worker instance that received the message ``delivery_tag``."""
    return f"{HELD_PREFIX}:{delivery_tag}"


#: Redis (cache database), written by ``gaitpref precompute``
#: (:mod:`services.optimizer_worker.precompute`), per robot model id and solver-options hash
#: (the gait cache's namespace): ``gaitpref:feasibility:<model_id>:<options hash>`` = the
#: ``FeasibilityMap`` JSON (:mod:`shared.schemas.feasibility`), read by the learner's side;
#: ``...:outcomes`` = hash ``<cache action key>`` -> ``PrecomputeOutcome`` JSON (one per action
#: precomputed); ``...:inflight`` = hash ``<cache action key>`` -> ``InflightTask`` JSON (a task
#: submitted and not finished yet, adopted by the next run after a kill).
FEASIBILITY_PREFIX = "gaitpref:feasibility"


def feasibility_key(model_id: str, options_hash: str) -> str:
    """Redis key ``gaitpref:feasibility:<model_id>:<options_hash>`` of the feasibility map."""
    return f"{FEASIBILITY_PREFIX}:{model_id}:{options_hash}"


def precompute_outcomes_key(model_id: str, options_hash: str) -> str:
    """Redis hash ``gaitpref:feasibility:<model_id>:<options_hash>:outcomes``."""
    return f"{feasibility_key(model_id, options_hash)}:outcomes"


def precompute_inflight_key(model_id: str, options_hash: str) -> str:
    """Redis hash ``gaitpref:feasibility:<model_id>:<options_hash>:inflight``."""
    return f"{feasibility_key(model_id, options_hash)}:inflight"


# ---- zenoh (robot bridge, preferences) ------------------------------------------------------
ZENOH_PREFIX = "gaitpref"

# ---- zenoh: robot bridge (services/robot_bridge, schemas in shared/schemas/bridge.py) -------
# Two hops share one prefix per robot: the learner talks to the bridge on the top-level leaves,
# the bridge talks to the robot-side controller (real or simulated) on the ``robot/`` leaves.
ROBOTS_PREFIX = f"{ZENOH_PREFIX}/robots"

#: learner -> bridge: a ``GaitCommand`` (JSON), reliable, congestion control BLOCK.
GAIT_LEAF = "gait"
#: learner -> bridge: a ``TrialControl`` (JSON: start / stop / estop), reliable, BLOCK.
CONTROL_LEAF = "control"
#: learner or an operator -> bridge and controller: a ``TrialControl`` with command ``estop``
#: (JSON), reliable, BLOCK, express, real-time priority. The one key operators may stop a
#: trial on (the router's ACL, :mod:`shared.zenoh_acl`, keeps ``control`` the learner's).
ESTOP_LEAF = "estop"
#: bridge -> learner: ``TrialState`` updates (JSON), reliable, BLOCK.
TRIAL_STATE_LEAF = "trial/state"
#: bridge -> learner: one ``TrialSummary`` (JSON) per finished trial, reliable, BLOCK.
TRIAL_SUMMARY_LEAF = "trial/summary"
#: bridge or controller -> anyone: ``ErrorReport`` (JSON) for every rejected message, BLOCK.
ERRORS_LEAF = "errors"
#: bridge -> controller: the accepted ``GaitCommand``, reliable, BLOCK.
ROBOT_GAIT_LEAF = "robot/gait"
#: bridge -> controller: ``TrialControl``, reliable, BLOCK, express, real-time priority.
ROBOT_CONTROL_LEAF = "robot/control"
#: bridge -> controller: a ``BridgeHeartbeat`` (JSON) every 0.1 s while a trial runs, reliable,
#: express, real-time priority; the controller stops a trial whose heartbeats stop.
ROBOT_HEARTBEAT_LEAF = "robot/heartbeat"
#: controller -> anyone: binary ``TelemetryBatch`` frames (shared/schemas/bridge.py), DROP.
ROBOT_TELEMETRY_LEAF = "robot/telemetry"
#: controller -> bridge: ``RobotStatus`` (JSON) on every trial transition, reliable, BLOCK.
ROBOT_STATUS_LEAF = "robot/status"
#: controller queryable: replies with ``RobotInfo`` (JSON: robot id, model id, rate).
ROBOT_INFO_LEAF = "robot/info"
#: bridge queryable, asked by the learner only (the router's ACL): the query's payload is a
#: ``TrialQuery`` (JSON: a trial id), the reply a ``TrialQueryReply`` (JSON: running, finished
#: with its summary, or unknown). A restarted learner asks it for the trial it left.
TRIAL_QUERY_LEAF = "trial/query"
#: liveliness tokens: ``alive/robot`` (controller) and ``alive/bridge`` (bridge).
ALIVE_ROBOT_LEAF = "alive/robot"
ALIVE_BRIDGE_LEAF = "alive/bridge"

ROBOT_LEAVES = (
    GAIT_LEAF,
    CONTROL_LEAF,
    ESTOP_LEAF,
    TRIAL_STATE_LEAF,
    TRIAL_SUMMARY_LEAF,
    TRIAL_QUERY_LEAF,
    ERRORS_LEAF,
    ROBOT_GAIT_LEAF,
    ROBOT_CONTROL_LEAF,
    ROBOT_HEARTBEAT_LEAF,
    ROBOT_TELEMETRY_LEAF,
    ROBOT_STATUS_LEAF,
    ROBOT_INFO_LEAF,
    ALIVE_ROBOT_LEAF,
    ALIVE_BRIDGE_LEAF,
)


def robot_key(robot_id: str, leaf: str) -> str:
    """Key expression ``gaitpref/robots/<robot_id>/<leaf>`` of one robot.

    Args:
        robot_id: one key-expression chunk: no ``/``, ``*``, ``$``, ``?``, ``#`` or spaces.
        leaf: one of :data:`ROBOT_LEAVES`.

    Raises:
        InputError: if ``robot_id`` is not a single plain chunk or ``leaf`` is unknown.
    """
    return _key(
        ROBOTS_PREFIX, "robot_id", robot_id, leaf, ROBOT_LEAVES,
        "use letters, digits, '-' or '_' (e.g. 'amber3m-sim')",
    )


def _key(
    prefix: str, field: str, chunk: str, leaf: str, leaves: tuple[str, ...], fix: str
) -> str:
    """``<prefix>/<chunk>/<leaf>``, or :class:`InputError` naming ``field`` or ``leaf``."""
    from shared.errors import InputError

    _check_chunk(field, chunk, fix)
    if leaf not in leaves:
        raise InputError("leaf", f"{leaf!r} is unknown", f"use one of {leaves}")
    return f"{prefix}/{chunk}/{leaf}"


def _check_chunk(field: str, chunk: str, fix: str) -> None:
    """:class:`InputError` naming ``field`` unless ``chunk`` is one plain key-expression chunk."""
    from shared.errors import InputError

    if not chunk or any(ch in chunk for ch in "/*$?# "):
        raise InputError(field, f"{chunk!r} is not a single key-expression chunk", fix)


# ---- zenoh + Redis: preference experiments (services/learner/experiment*.py, schemas in
# shared/schemas/experiment.py) -------------------------------------------------------------
EXPERIMENTS_PREFIX = f"{ZENOH_PREFIX}/experiments"

#: service -> anyone: ``ExperimentState`` (JSON) on every change; also a queryable (current).
EXPERIMENT_STATE_LEAF = "state"
#: any client -> service: ``Preference`` (JSON), reliable, BLOCK. An operator sends on its own
#: ``preference/<operator>`` (:func:`preference_key`): the router's ACL lets only the
#: authenticated ``operator-<operator>`` publish there, so the key names who sent it.
EXPERIMENT_PREFERENCE_LEAF = "preference"
#: service -> clients: ``PreferenceAck`` (JSON), one per preference message.
EXPERIMENT_ACK_LEAF = "ack"
#: service -> anyone: ``ExperimentError`` (JSON) for every rejected message.
EXPERIMENT_ERRORS_LEAF = "errors"

EXPERIMENT_LEAVES = (
    EXPERIMENT_STATE_LEAF,
    EXPERIMENT_PREFERENCE_LEAF,
    EXPERIMENT_ACK_LEAF,
    EXPERIMENT_ERRORS_LEAF,
)

#: Redis: ``gaitpref:experiment:<id>`` = the ``ExperimentRecord`` JSON; ``...:<id>:log`` = a
#: list of every received preference payload and rejection; ``gaitpref:experiments`` = the set
#: of experiment ids.
EXPERIMENT_RECORD_PREFIX = "gaitpref:experiment"
EXPERIMENT_INDEX_KEY = "gaitpref:experiments"


def experiment_key(experiment_id: str, leaf: str) -> str:
    """Key expression ``gaitpref/experiments/<experiment_id>/<leaf>``.

    Raises:
        InputError: if ``experiment_id`` is not a single plain chunk or ``leaf`` is unknown.
    """
    return _key(
        EXPERIMENTS_PREFIX, "experiment_id", experiment_id, leaf, EXPERIMENT_LEAVES,
        "use letters, digits, '.', '-' or '_' (e.g. 'amber-2026-01')",
    )


def preference_key(experiment_id: str, operator: str) -> str:
    """Key expression ``gaitpref/experiments/<experiment_id>/preference/<operator>``.

    Raises:
        InputError: if ``experiment_id`` or ``operator`` is not a single plain chunk.
    """
    _check_chunk("operator", operator, "use letters, digits, '.', '-' or '_' (e.g. 'alice')")
    return f"{experiment_key(experiment_id, EXPERIMENT_PREFERENCE_LEAF)}/{operator}"


def operator_of_preference_key(key_expr: str) -> str | None:
    """The ``<operator>`` of a :func:`preference_key`, or None for the bare preference key."""
    head, sep, operator = key_expr.rpartition(f"/{EXPERIMENT_PREFERENCE_LEAF}/")
    return operator if sep and head.startswith(EXPERIMENTS_PREFIX + "/") and operator else None


# ---- Redis: recorded telemetry of experiment trials (services/learner/telemetry_recorder.py) --
#: Redis (experiment store): ``gaitpref:experiment:<id>:telemetry`` = the set of trial ids whose
#: telemetry was recorded; ``...:telemetry:<trial_id>`` = a list of binary chunks of that
#: trial's frames, downsampled (:mod:`services.learner.telemetry_recorder`). Written by the
#: experiment service (the learner's ACL user, ``~gaitpref:experiment*``), read with ``SMEMBERS``
#: and ``LRANGE`` (also allowed to the read-only ``operator`` user).
EXPERIMENT_TELEMETRY_LEAF = "telemetry"


def experiment_telemetry_index_key(experiment_id: str, *,
                                   prefix: str = EXPERIMENT_RECORD_PREFIX) -> str:
    """Redis set ``gaitpref:experiment:<experiment_id>:telemetry`` of recorded trial ids."""
    return f"{prefix}:{experiment_id}:{EXPERIMENT_TELEMETRY_LEAF}"


def experiment_telemetry_key(experiment_id: str, trial_id: str, *,
                             prefix: str = EXPERIMENT_RECORD_PREFIX) -> str:
    """Redis list ``gaitpref:experiment:<experiment_id>:telemetry:<trial_id>`` of one trial's
    recorded telemetry chunks."""
    return f"{experiment_telemetry_index_key(experiment_id, prefix=prefix)}:{trial_id}"
