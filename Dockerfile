# One image for every gaitpref service; compose.yaml picks the command.
#
# Build arguments (all optional; the defaults build anywhere a registry is reachable):
#   BASE_IMAGE   a Debian bookworm image. The default is the official Python 3.11 image pinned by
#                digest (re-pin: `docker buildx imagetools inspect python:3.11-slim-bookworm`).
#                CI, which reaches no registry, passes local/debian:bookworm
#                (scripts/docker-base-image.sh), whose Python is Debian's 3.11.
#   PIP_CERT     a CA bundle pip must trust (a TLS-intercepting proxy), as a path inside the
#                build: put the file in .docker-build/ (copied to /tmp/build/), e.g.
#                PIP_CERT=/tmp/build/ca-certificates.crt; scripts/compose-smoke.sh does so with
#                the host's bundle.
#   PIP_INDEX_URL, PIP_EXTRA_INDEX_URL   another package index (empty: PyPI).
# Python dependencies come from requirements.lock (hash-checked), then the project itself is
# installed without dependencies, so the image runs exactly the locked versions.
# (empty = the default, so compose can always pass the argument)
ARG BASE_IMAGE=""
FROM ${BASE_IMAGE:-python:3.11-slim-bookworm@sha256:a83ba18aef0f865b1a4a611c2cf460fe446f2795673bbb9fe43be570439e3b39}

ARG PIP_CERT=""
ARG PIP_INDEX_URL=""
ARG PIP_EXTRA_INDEX_URL=""
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 \
    PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/gaitpref PATH=/opt/gaitpref/bin:$PATH

# libgomp1: OpenMP runtime of the Pinocchio wheels. A bare Debian base has no Python: then
# Debian's 3.11 and venv too (the official image has its own; the venv's pip comes from ensurepip).
RUN python_pkgs="$(command -v python3 >/dev/null 2>&1 || echo python3 python3-venv)" \
    && apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
       libgomp1 ca-certificates $python_pkgs \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/gaitpref

WORKDIR /app
COPY .docker-build/ /tmp/build/
COPY requirements.lock ./
# (an empty build argument is unset, not passed to pip as an empty value)
RUN [ -n "$PIP_CERT" ] || unset PIP_CERT; \
    [ -n "$PIP_INDEX_URL" ] || unset PIP_INDEX_URL; \
    [ -n "$PIP_EXTRA_INDEX_URL" ] || unset PIP_EXTRA_INDEX_URL; \
    pip install --require-hashes --no-deps -r requirements.lock

COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install --no-deps --no-build-isolation . && rm -rf /tmp/build build
COPY deploy/gaitpref-env.sh /usr/local/bin/gaitpref-env

RUN useradd --uid 10001 --create-home --shell /usr/sbin/nologin gaitpref
USER gaitpref
# gaitpref-env turns GAITPREF_*_FILE variables (secret files) into GAITPREF_* ones, then runs
# the command; healthchecks run through it too.
ENTRYPOINT ["gaitpref-env", "gaitpref"]
