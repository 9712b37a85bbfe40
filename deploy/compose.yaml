# tracker-homing next to a Zenoh router. Needs Docker Compose v2 (`docker compose`; v1's
# docker-compose cannot read this file) and BuildKit (Docker Engine >= 23, or buildx).
#   docker compose -f deploy/compose.yaml up -d --build                 # router + service
#   docker compose -f deploy/compose.yaml --profile sim up -d --build   # + simulated tracker
# Ports are published on 127.0.0.1 only: set ZENOH_PUBLISH, REST_PUBLISH, MAVLINK_PUBLISH
# (ADDRESS:PORT of the host) to open or move them (deploy/README.md, "Ports").
# Secure variant (user/password + access control): add -f deploy/compose.secure.yaml,
# see deploy/README.md.
name: tracker-homing

services:
  router:
    # keep this tag equal to the eclipse-zenoh version pinned in pyproject.toml
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    init: true
    command: ["-c", "/etc/zenoh/router.json5"]
    environment:
      RUST_LOG: info
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "${ZENOH_PUBLISH:-127.0.0.1:7447}:7447/tcp" # Zenoh
      - "${REST_PUBLISH:-127.0.0.1:8000}:8000/tcp" # REST plugin (HTTP), open setup only

  service:
    # the one service that builds the image; sim runs the same image
    image: tracker-homing:0.1.0
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        PYTHON_DIGEST: ${PYTHON_DIGEST:-}
    restart: unless-stopped
    init: true
    depends_on:
      - router
    command:
      - serve
      - --zenoh-config
      - /etc/tracker-homing/service.json5
      - --tracker
      - vive1
      - --calibration-path
      - /var/lib/tracker-homing/{id}.json
      - --mavlink-in
      - udpin:0.0.0.0:14550
    volumes:
      - calibration:/var/lib/tracker-homing
      - ./zenoh/service.json5:/etc/tracker-homing/service.json5:ro
    ports:
      # MAVLink VISION_POSITION_ESTIMATE in: no authentication, keep it on a trusted interface
      - "${MAVLINK_PUBLISH:-127.0.0.1:14550}:14550/udp"

  sim:
    image: tracker-homing:0.1.0
    pull_policy: never # built by service
    profiles: ["sim"]
    init: true
    depends_on:
      - router
      - service
    command: ["sim", "--tracker", "vive1", "--connect", "tcp/router:7447"]
    healthcheck:
      disable: true

volumes:
  # one JSON file per tracker: /var/lib/tracker-homing/<id>.json inside the service container
  calibration: {}
