# tracker-homing next to a Zenoh router.
#   docker compose -f deploy/compose.yaml up -d --build                 # router + service
#   docker compose -f deploy/compose.yaml --profile sim up -d --build   # + simulated tracker
# Secure variant (user/password + access control): add -f deploy/compose.secure.yaml,
# see deploy/README.md.
name: tracker-homing

x-tracker-homing-image: &tracker-homing-image
  image: tracker-homing:0.1.0
  build:
    context: ..
    dockerfile: deploy/Dockerfile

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
      - "7447:7447/tcp" # Zenoh
      - "8000:8000/tcp" # REST plugin (HTTP)

  service:
    <<: *tracker-homing-image
    restart: unless-stopped
    init: true
    depends_on:
      - router
    environment:
      HEALTHCHECK_TRACKER: vive1
      HEALTHCHECK_CONNECT: tcp/router:7447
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
      - "14550:14550/udp" # MAVLink VISION_POSITION_ESTIMATE in

  sim:
    <<: *tracker-homing-image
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
