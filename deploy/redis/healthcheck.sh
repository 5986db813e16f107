#!/bin/sh
# Health check: an authenticated PING (password from the secret file, through the environment).
set -eu
REDISCLI_AUTH="$(cat "${REDIS_PASSWORD_FILE:-/run/secrets/redis_password}")"
export REDISCLI_AUTH
[ "$(redis-cli -h 127.0.0.1 ping)" = PONG ]
