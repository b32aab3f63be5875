# The BeaconLoc image: `beaconloc` is the entrypoint, so the command picks the process:
#   docker run --rm IMAGE server | robots --count 3 --connect tcp/zenoh:7447 | router ...
# Nothing here assumes localhost: addresses come from BEACONLOC_* variables or flags (see
# docker-compose.yml, which also holds the healthcheck). Two stages:
#   runtime  the locked runtime set (requirements/runtime.lock, hashes checked) and the package,
#            run as the non-root user `beaconloc`
#   test     runtime plus the locked dev set (requirements/dev.lock), Debian's postgresql
#            and tests/ (the compose `tests` service)
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# Only the lock before its install, so that no other change rebuilds the image's slowest layer.
COPY requirements/runtime.lock ./requirements/runtime.lock
RUN pip install --require-hashes --no-deps -r requirements/runtime.lock
COPY pyproject.toml README.md ./
COPY beaconloc ./beaconloc
COPY server ./server
COPY clients ./clients
COPY web ./web
# The ROS 2 interface package: its .msg files are the types the server registers.
COPY beaconloc_msgs ./beaconloc_msgs
ENV BEACONLOC_MSGS_DIR=/app/beaconloc_msgs/msg
RUN pip install --no-deps --no-build-isolation --no-index . \
    && pip check \
    && rm -rf build ./*.egg-info \
    && useradd --system --user-group --uid 10001 --create-home --home-dir /home/beaconloc beaconloc \
    && mkdir -p /data \
    && chown beaconloc:beaconloc /data
# The compose `setup` service runs `python -m deploy.register_world` from /app.
COPY deploy ./deploy
USER beaconloc
# REST API, viewer (the Zenoh router is its own image, eclipse/zenoh).
EXPOSE 8080 8081
ENTRYPOINT ["beaconloc"]
CMD ["--help"]

FROM runtime AS test
USER root
# Debian's PostgreSQL: the compose suite runs docker-compose.yml's postgres service as a local
# process too (tests/integration/compose/local_postgres.py), as on CI.
RUN apt-get update \
    && apt-get install -y --no-install-recommends postgresql \
    && rm -rf /var/lib/apt/lists/*
COPY requirements/dev.lock ./requirements/dev.lock
RUN pip install --require-hashes --no-deps -r requirements/dev.lock && pip check
COPY tests ./tests
COPY Dockerfile docker-compose.yml .dockerignore ./
USER beaconloc
ENTRYPOINT ["python", "-m", "pytest"]
CMD ["tests/integration/compose", "-p", "no:cacheprovider"]
