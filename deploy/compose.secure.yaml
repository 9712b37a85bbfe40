# Secure overlay: user/password authentication + default-deny access control on the router.
#   docker compose -f deploy/compose.yaml -f deploy/compose.secure.yaml up -d --build
# Before the first start, replace every EXAMPLE-ONLY password (deploy/README.md, "Secure setup").
services:
  router:
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      # the secure router config replaces the open one at the same path
      - ./zenoh/secure/router.json5:/etc/zenoh/router.json5:ro
      - ./zenoh/secure/credentials.txt:/etc/zenoh/credentials.txt:ro
      # optional TLS (see README): - ./tls:/etc/zenoh/tls:ro

  service:
    volumes:
      - ./zenoh/secure/service.json5:/etc/tracker-homing/service.json5:ro
      - ./zenoh/secure/viewer.json5:/etc/tracker-homing/viewer.json5:ro
    # The secure router refuses the image's health check (no credentials): ask status as a viewer.
    healthcheck:
      test:
        - CMD
        - tracker-homing
        - status
        - --tracker
        - vive1
        - --zenoh-config
        - /etc/tracker-homing/viewer.json5
        - --connect
        - tcp/router:7447
        - --timeout
        - "2"
      interval: 30s
      timeout: 10s
      start_period: 20s
      retries: 3

  sim:
    command:
      ["sim", "--tracker", "vive1", "--zenoh-config", "/etc/tracker-homing/feed.json5"]
    volumes:
      - ./zenoh/secure/feed.json5:/etc/tracker-homing/feed.json5:ro
