# BeaconLoc as a docker compose stack: the Zenoh router, PostgreSQL (the maps and beacons),
# the localization server (one or more replicas), nginx in front of them, a one-shot `setup`
# that registers the paper world's map and beacons through REST, and simulated robots.
#
#   docker compose up --build -d                     # the stack; REST on 127.0.0.1:8080
#   docker compose up -d --scale server=3            # three servers sharing the robots
#   docker compose --profile test run --rm tests     # the integration suite against it
#   docker compose down                              # stop (add -v to drop the database)
#
# Every address, port and path below is a ${VARIABLE:-default}; deploy/README.md lists them.
# The variables interpolated here are on purpose never named like the BEACONLOC_* settings
# that the processes read (BEACONLOC_ZENOH_CONNECT, BEACONLOC_DB_PATH, ...): a developer's
# shell set up for a local run cannot leak its loopback addresses into the containers.
# Secrets are the exception: BEACONLOC_API_TOKEN, from the shell or from an .env file beside
# this one (`echo BEACONLOC_API_TOKEN=$(openssl rand -hex 32) > .env`), is given as it is
# to the server (which then wants it on every write) and to setup (which sends it); unset
# or empty, the REST API stays open, as without compose. BEACONLOC_DB_PASSWORD likewise
# goes to postgres (its password) and to the server (libpq's PGPASSWORD); the database is
# published on no host port and, unless BEACONLOC_DB_AUTH=scram-sha-256, trusts the compose
# network, as the REST API without a token does.
# tests/integration/compose/ validates this file against the Compose Specification and runs
# it as local processes (tests/integration/compose/local.py, the path without an engine);
# tests/integration/test_compose_engine.py runs it on a real Docker engine (CI).

x-beaconloc: &beaconloc
  image: ${BEACONLOC_IMAGE:-beaconloc:0.1.0}
  build:
    context: .
    target: runtime
    args:
      # The Dockerfile's base (deploy/images/build-local.sh builds one from Debian).
      PYTHON_IMAGE: ${PYTHON_IMAGE:-python:3.11-slim-bookworm}
  init: true
  restart: unless-stopped

services:
  zenoh:
    image: ${BEACONLOC_ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    init: true
    restart: unless-stopped
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "${BEACONLOC_PUBLISH_ADDR:-127.0.0.1}:${BEACONLOC_PUBLISH_ZENOH:-7447}:7447"
    environment:
      RUST_LOG: ${BEACONLOC_ZENOH_LOG:-info}

  postgres:
    image: ${BEACONLOC_POSTGRES_IMAGE:-postgres:15}
    restart: unless-stopped
    stop_signal: SIGINT  # PostgreSQL's fast shutdown (the image's own STOPSIGNAL)
    environment:
      POSTGRES_USER: beaconloc
      POSTGRES_DB: beaconloc
      POSTGRES_PASSWORD: ${BEACONLOC_DB_PASSWORD:-}
      POSTGRES_HOST_AUTH_METHOD: ${BEACONLOC_DB_AUTH:-trust}
      PGDATA: /var/lib/postgresql/data/pgdata
    volumes:
      - beaconloc-data:/var/lib/postgresql/data
    expose:
      - "5432"
    healthcheck:
      # Over TCP: while the image initializes the database its server listens on no port.
      test: ["CMD", "pg_isready", "-h", "127.0.0.1", "-p", "5432", "-U", "beaconloc", "-d", "beaconloc"]
      interval: 2s
      timeout: 4s
      retries: 30
      start_period: 10s

  server:
    <<: *beaconloc
    command: ["server"]
    environment:
      BEACONLOC_ZENOH_CONNECT: ${BEACONLOC_ROUTER:-tcp/zenoh:7447}
      BEACONLOC_HTTP_HOST: ${BEACONLOC_BIND:-0.0.0.0}
      BEACONLOC_HTTP_PORT: ${BEACONLOC_SERVER_REST_PORT:-8080}
      BEACONLOC_VIEWER_PORT: ${BEACONLOC_SERVER_VIEWER_PORT:-8081}
      BEACONLOC_DB_URL: ${BEACONLOC_DATABASE:-postgresql://beaconloc@postgres:5432/beaconloc}
      PGPASSWORD: ${BEACONLOC_DB_PASSWORD:-}
      BEACONLOC_DEFAULT_MAP: ${BEACONLOC_MAP:-paper-world}
      BEACONLOC_LOG_LEVEL: ${BEACONLOC_SERVER_LOG_LEVEL:-INFO}
      BEACONLOC_API_TOKEN: ${BEACONLOC_API_TOKEN:-}
      # The servers' own secret (not the API token): the replicas prove it to each other
      # and sign what they say on the bus. Required (a server on PostgreSQL refuses to
      # start without it): put it in .env, see deploy/README.md.
      BEACONLOC_CLUSTER_KEY: ${BEACONLOC_CLUSTER_KEY:-}
    # No host port: the proxy publishes them, so that the service scales
    # (`docker compose up --scale server=3`: the replicas share the robots as shards).
    expose:
      - "${BEACONLOC_SERVER_REST_PORT:-8080}"
      - "${BEACONLOC_SERVER_VIEWER_PORT:-8081}"
    healthcheck:
      # Slim images have no curl: ask /readyz (store and bus up) with the standard library.
      test:
        - CMD
        - python
        - -c
        - "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('BEACONLOC_HTTP_PORT', '8080') + '/readyz', timeout=3)"
      interval: 5s
      timeout: 4s
      retries: 12
      start_period: 10s
    depends_on:
      zenoh:
        condition: service_started
      postgres:
        condition: service_healthy

  proxy:
    # One REST address and one viewer address for every server replica (round robin;
    # deploy/nginx/beaconloc.conf.template says how replicas are followed).
    image: ${BEACONLOC_PROXY_IMAGE:-nginx:1.27.3-alpine}
    restart: unless-stopped
    volumes:
      - ./deploy/nginx:/etc/nginx/templates:ro
    environment:
      NGINX_ENTRYPOINT_LOCAL_RESOLVERS: "1"
      NGINX_ENVSUBST_FILTER: "^(NGINX_LOCAL_RESOLVERS|REST_.*|VIEWER_.*)$$"
      REST_PORT: "8080"
      REST_UPSTREAM: server:${BEACONLOC_SERVER_REST_PORT:-8080}
      REST_BODY_LIMIT: "16777216"  # the server's max_body_bytes (16 MiB)
      VIEWER_PORT: "8081"
      VIEWER_UPSTREAM: server:${BEACONLOC_SERVER_VIEWER_PORT:-8081}
    ports:
      - "${BEACONLOC_PUBLISH_ADDR:-127.0.0.1}:${BEACONLOC_PUBLISH_REST:-8080}:8080"
      - "${BEACONLOC_PUBLISH_ADDR:-127.0.0.1}:${BEACONLOC_PUBLISH_VIEWER:-8081}:8081"
    depends_on:
      server:
        condition: service_healthy

  setup:
    <<: *beaconloc
    restart: "no"
    entrypoint: ["python", "-m", "deploy.register_world"]
    environment:
      BEACONLOC_API_TOKEN: ${BEACONLOC_API_TOKEN:-}  # sent on its REST writes
    command:
      - --api
      - http://${BEACONLOC_SERVER_HOST:-server}:${BEACONLOC_SERVER_REST_PORT:-8080}/api/v1
      - --map
      - ${BEACONLOC_MAP:-paper-world}
      - --landmarks
      - "20"
      - --beacons
      - "6"
    depends_on:
      server:
        condition: service_healthy

  robots:
    <<: *beaconloc
    command:
      - robots
      - --count
      - ${BEACONLOC_ROBOTS:-3}
      - --connect
      - ${BEACONLOC_ROUTER:-tcp/zenoh:7447}
      - --rate
      - ${BEACONLOC_ROBOT_RATE:-1.0}
    depends_on:
      zenoh:
        condition: service_started
      setup:
        condition: service_completed_successfully

  tests:
    image: ${BEACONLOC_TEST_IMAGE:-beaconloc-tests:0.1.0}
    build:
      context: .
      target: test
    profiles: ["test"]
    init: true
    entrypoint: ["python", "-m", "pytest"]
    command: ["tests/integration/compose", "-p", "no:cacheprovider"]
    environment:
      BEACONLOC_TEST_API: http://${BEACONLOC_SERVER_HOST:-server}:${BEACONLOC_SERVER_REST_PORT:-8080}/api/v1
      BEACONLOC_TEST_ZENOH: ${BEACONLOC_ROUTER:-tcp/zenoh:7447}
      BEACONLOC_TEST_VIEWER: http://${BEACONLOC_SERVER_HOST:-server}:${BEACONLOC_SERVER_VIEWER_PORT:-8081}
      BEACONLOC_TEST_ROBOTS: ${BEACONLOC_ROBOTS:-3}
      BEACONLOC_TEST_MAP: ${BEACONLOC_MAP:-paper-world}
      BEACONLOC_TEST_PROXY_API: http://proxy:8080/api/v1
      BEACONLOC_TEST_PROXY_VIEWER: http://proxy:8081
    depends_on:
      server:
        condition: service_healthy
      proxy:
        condition: service_started
      setup:
        condition: service_completed_successfully
      robots:
        condition: service_started

volumes:
  beaconloc-data: {}
