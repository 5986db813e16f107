"""Container health checks that are not a zenoh session (those are ``gaitpref router --check``).

``python -m services.local.healthcheck worker``: the optimizer worker of this container answers
a Celery ``ping`` (remote control over the broker) within the timeout. The worker's node name
is ``gaitpref-<pid>@<hostname>`` (:func:`services.optimizer_worker.worker_commands.worker_argv`),
so a reply from a node ``...@<this container's hostname>`` is this container's worker. Settings
(broker, password) come from the environment, as the worker's do.
"""

from __future__ import annotations

import socket
import sys

from services.optimizer_worker.settings import WorkerSettings


def worker_alive(settings: WorkerSettings, *, hostname: str, timeout_s: float = 3.0) -> list[str]:
    """The Celery nodes ``*@hostname`` that answered a ping within ``timeout_s`` (may be empty)."""
    from services.optimizer_worker.celery_app import make_app

    app = make_app(settings)
    try:
        replies = app.control.ping(timeout=timeout_s) or []
    finally:
        app.close()
    return [node for reply in replies for node in reply if node.endswith(f"@{hostname}")]


def main(argv: list[str] | None = None) -> int:
    """``worker [TIMEOUT_S]``: exit 0 if this host's worker answers, else 1 (why on stderr)."""
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] != "worker":
        print("usage: python -m services.local.healthcheck worker [TIMEOUT_S]", file=sys.stderr)
        return 2
    timeout_s = float(args[1]) if len(args) > 1 else 3.0
    hostname = socket.gethostname()
    nodes = worker_alive(WorkerSettings(), hostname=hostname, timeout_s=timeout_s)
    if not nodes:
        print(f"no Celery worker @{hostname} answered a ping within {timeout_s:g} s",
              file=sys.stderr)
        return 1
    print(", ".join(nodes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
