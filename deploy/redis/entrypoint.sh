#!/bin/sh
# Start redis-server with the ACL users of /etc/gaitpref/users.acl, whose passwords come from
# the secret files $REDIS_SECRETS_DIR/redis_<role> (default /run/secrets; never argv, and only
# their SHA-256 in the aclfile). Runs as root to read the secrets, then as the redis user.
set -eu
secrets="${REDIS_SECRETS_DIR:-/run/secrets}"
acl=/run/gaitpref-redis/users.acl
gaitpref-redis-acl /etc/gaitpref/users.acl "$secrets" "$acl"
if [ "$(id -u)" = 0 ]; then
  chown redis:redis "$acl"
  exec setpriv --reuid=redis --regid=redis --init-groups \
    redis-server /etc/gaitpref/redis.conf "$@"
fi
exec redis-server /etc/gaitpref/redis.conf "$@"
