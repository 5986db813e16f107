#!/bin/sh
# Start redis-server with the password of the secret file $REDIS_PASSWORD_FILE (never argv).
set -eu
secret="${REDIS_PASSWORD_FILE:-/run/secrets/redis_password}"
if [ ! -s "$secret" ]; then
  echo "gaitpref-redis: no password in $secret (mount the redis_password secret there)" >&2
  exit 78
fi
umask 077
# requirepass "<password>": quotes and backslashes escaped for redis.conf
printf 'requirepass "%s"\n' "$(sed 's/[\\"]/\\&/g' "$secret" | tr -d '\n')" \
  > /run/gaitpref-redis/auth.conf
exec redis-server /etc/gaitpref/redis.conf "$@"
