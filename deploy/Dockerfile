# tracker-homing service image. Needs BuildKit (Docker Engine >= 23, or docker buildx), for the
# RUN --mount below; no "# syntax=" line, so no frontend is fetched and offline builds work.
# Build from the repository root:
#   docker build -f deploy/Dockerfile -t tracker-homing:0.1.0 .
# or let deploy/compose.yaml build it (docker compose -f deploy/compose.yaml build).
#
# Reproducible: every Python package comes from deploy/requirements.lock (runtime) and
# deploy/build-requirements.lock (build backend), pinned with hashes (`make lock`). Pin the base
# image too by giving its digest, e.g. from `docker buildx imagetools inspect python:3.11-slim`:
#   docker build --build-arg PYTHON_DIGEST=sha256:<digest> -f deploy/Dockerfile ...
# (compose passes PYTHON_DIGEST from the environment). Without it the tag alone is used.

ARG PYTHON_IMAGE=python:3.11-slim
ARG PYTHON_DIGEST=

FROM ${PYTHON_IMAGE}${PYTHON_DIGEST:+@}${PYTHON_DIGEST} AS base
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_ROOT_USER_ACTION=ignore \
    PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1

# ---- build stage: the wheel of this repository, with the pinned build backend ----
FROM base AS build
WORKDIR /src
COPY deploy/build-requirements.lock ./
RUN pip install --require-hashes --only-binary :all: -r build-requirements.lock
COPY pyproject.toml README.md ./
COPY service ./service
RUN pip wheel --no-deps --no-build-isolation --wheel-dir /wheels .

# ---- runtime ----
FROM base
# non-root user; its home holds the calibration files (the compose volume is mounted there)
RUN groupadd --system --gid 10001 tracker \
    && useradd --system --uid 10001 --gid tracker --home-dir /var/lib/tracker-homing \
       --shell /usr/sbin/nologin tracker \
    && mkdir -p /var/lib/tracker-homing /run/tracker-homing /etc/tracker-homing \
    && chown tracker:tracker /var/lib/tracker-homing /run/tracker-homing

# The dependency layer depends on the lock alone: a source change reuses it from the cache.
COPY deploy/requirements.lock /etc/tracker-homing/requirements.lock
RUN pip install --require-hashes --only-binary :all: --no-deps \
        -r /etc/tracker-homing/requirements.lock

COPY deploy/zenoh/service.json5 /etc/tracker-homing/service.json5
# the project itself, from the build stage's wheel only: nothing is downloaded here, and
# pip check proves the locked packages satisfy every requirement the wheel declares
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-index --no-deps /wheels/tracker_homing-*.whl && pip check

WORKDIR /var/lib/tracker-homing
USER tracker

# MAVLink VISION_POSITION_ESTIMATE input (see --mavlink-in below)
EXPOSE 14550/udp

# Healthy = the service process serves its trackers: `serve` rewrites this file every second
# (TRACKER_HOMING_HEALTH_FILE is its --health-file) and the check reads it, no Zenoh session
# needed. The router link is shown in the check's output, not judged (deploy/README.md).
# `python -m tracker_homing.cli.health` is `tracker-homing health` without the rest of the CLI.
ENV TRACKER_HOMING_HEALTH_FILE=/run/tracker-homing/health.json
HEALTHCHECK --interval=10s --timeout=10s --start-period=30s --retries=3 \
    CMD ["python", "-m", "tracker_homing.cli.health", "--file", "/run/tracker-homing/health.json"]

ENTRYPOINT ["tracker-homing"]
CMD ["serve", "--zenoh-config", "/etc/tracker-homing/service.json5", \
     "--tracker", "vive1", \
     "--calibration-path", "/var/lib/tracker-homing/{id}.json", \
     "--mavlink-in", "udpin:0.0.0.0:14550"]
