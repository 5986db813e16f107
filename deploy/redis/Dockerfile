# Redis of the deployment: broker, result backend, gait cache and experiment records.
#
# REDIS_BASE_IMAGE: the official image pinned by digest (the default; re-pin with
# `docker buildx imagetools inspect redis:7.4-bookworm`), or any Debian bookworm image, e.g.
# CI's local/debian:bookworm, into which Debian's redis-server is installed. The same
# configuration, ACL users (users.acl), entry point and health check either way.
ARG REDIS_BASE_IMAGE=""
FROM ${REDIS_BASE_IMAGE:-redis:7.4-bookworm@sha256:b6b6e3dc0c0952737748e55d5d885272840c7e42ba41ab1d5489f693419882f5}
RUN if ! command -v redis-server >/dev/null 2>&1; then \
      apt-get update \
      && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
         redis-server redis-tools \
      && rm -rf /var/lib/apt/lists/*; \
    fi \
    && mkdir -p /data /run/gaitpref-redis \
    && chown redis:redis /data /run/gaitpref-redis && chmod 700 /run/gaitpref-redis
COPY redis.conf users.acl /etc/gaitpref/
COPY entrypoint.sh /usr/local/bin/gaitpref-redis
COPY render-acl.sh /usr/local/bin/gaitpref-redis-acl
COPY healthcheck.sh /usr/local/bin/gaitpref-redis-health
# The entry point starts as root to read the secret files (0600, not the redis user's), writes
# the aclfile for the redis user, then runs redis-server as redis (setpriv).
WORKDIR /data
ENTRYPOINT ["gaitpref-redis"]
