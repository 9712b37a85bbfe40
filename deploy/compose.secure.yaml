# Secure overlay: user/password authentication + default-deny access control on the router.
#   docker compose -f deploy/compose.yaml -f deploy/compose.secure.yaml up -d --build
# Before the first start, replace every EXAMPLE-ONLY password (deploy/README.md, "Secure setup").
# The service's health check needs no credentials (it reads the service's health file).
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

  sim:
    command:
      ["sim", "--tracker", "vive1", "--zenoh-config", "/etc/tracker-homing/feed.json5"]
    volumes:
      - ./zenoh/secure/feed.json5:/etc/tracker-homing/feed.json5:ro
