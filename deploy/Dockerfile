# syntax=docker/dockerfile:1
# tracker-homing service image. Build from the repository root:
#   docker build -f deploy/Dockerfile -t tracker-homing:0.1.0 .
# or let deploy/compose.yaml build it (docker compose -f deploy/compose.yaml up --build).

ARG PYTHON_IMAGE=python:3.11-slim

# ---- stage 1: build the wheel of this repository and of all its dependencies ----
FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY service ./service
RUN pip wheel --wheel-dir /wheels .

# ---- stage 2: runtime ----
FROM ${PYTHON_IMAGE}
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
# install from the wheels only: the image never builds or downloads anything at this point
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-index --find-links /wheels tracker-homing

# non-root user; the calibration files live on a volume it owns
RUN groupadd --system --gid 10001 tracker \
    && useradd --system --uid 10001 --gid tracker --home-dir /var/lib/tracker-homing \
       --shell /usr/sbin/nologin tracker \
    && mkdir -p /var/lib/tracker-homing /etc/tracker-homing \
    && chown tracker:tracker /var/lib/tracker-homing
COPY deploy/zenoh/service.json5 /etc/tracker-homing/service.json5
VOLUME ["/var/lib/tracker-homing"]
WORKDIR /var/lib/tracker-homing
USER tracker

# MAVLink VISION_POSITION_ESTIMATE input (see --mavlink-in below)
EXPOSE 14550/udp

# Healthy = the service answers its own status queryable through the router.
ENV HEALTHCHECK_TRACKER=vive1 HEALTHCHECK_CONNECT=tcp/router:7447
HEALTHCHECK --interval=30s --timeout=10s --start-period=20s --retries=3 \
    CMD tracker-homing status --tracker "$HEALTHCHECK_TRACKER" \
        --connect "$HEALTHCHECK_CONNECT" --timeout 2 > /dev/null || exit 1

ENTRYPOINT ["tracker-homing"]
CMD ["serve", "--zenoh-config", "/etc/tracker-homing/service.json5", \
     "--tracker", "vive1", \
     "--calibration-path", "/var/lib/tracker-homing/{id}.json", \
     "--mavlink-in", "udpin:0.0.0.0:14550"]
