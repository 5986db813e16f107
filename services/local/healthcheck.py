"""Container health checks that are not a zenoh session (those are ``gaitpref router --check``).

``python -m services.local.healthcheck worker``: the optimizer worker of this container is
alive when its heartbeat key is in the broker's Redis. A worker's main process refreshes
:func:`shared.keys.worker_heartbeat_key` of its node name every
:data:`~services.optimizer_worker.celery_app.HEARTBEAT_PERIOD_S` seconds with a TTL of
:data:`~services.optimizer_worker.celery_app.HEARTBEAT_TTL_S`
(:class:`services.optimizer_worker.celery_app.Heartbeat`), so a stopped or hung worker's key is
gone within the TTL. No Celery remote control is needed (workers answer no ``ping``). The
worker's node name is ``gaitpref-<pid>@<hostname>``
(:func:`services.optimizer_worker.worker_commands.worker_argv`), so a key ``...@<this
container's hostname>`` is this container's worker. Settings (broker, user, password) come from
the environment, as the worker's do.
"""

from __future__ import annotations

import socket
import sys

import redis

from services.optimizer_worker.settings import WorkerSettings
from shared import keys
from shared.redis_client import redis_client


def worker_alive(settings: WorkerSettings, *, hostname: str) -> list[str]:
    """The Celery nodes ``*@hostname`` whose heartbeat key is in the broker (may be empty).

    Raises:
        redis.exceptions.RedisError: the broker is unreachable or refuses the credentials.
    """
    client = redis_client(settings.redis, settings.resolved_broker_url)
    prefix = keys.worker_heartbeat_key("")
    try:
        found = client.scan_iter(match=keys.worker_heartbeat_key(f"*@{hostname}"), count=1000)
        return sorted(k.decode()[len(prefix):] for k in found)
    finally:
        client.close()


def main(argv: list[str] | None = None) -> int:
    """``worker``: exit 0 if this host's worker has a heartbeat, else 1 (why on stderr)."""
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] != "worker" or len(args) > 2:
        print("usage: python -m services.local.healthcheck worker", file=sys.stderr)
        return 2
    hostname = socket.gethostname()
    try:
        nodes = worker_alive(WorkerSettings(), hostname=hostname)
    except redis.exceptions.RedisError as exc:  # unreachable, or the credentials refused
        print(f"the broker is unreachable or refused this worker's user: {exc}",
              file=sys.stderr)
        return 1
    if not nodes:
        print(f"no heartbeat of a Celery worker @{hostname} "
              f"({keys.worker_heartbeat_key('*@' + hostname)} is not in the broker)",
              file=sys.stderr)
        return 1
    print(", ".join(nodes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
