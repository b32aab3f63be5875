# PYTHON_IMAGE built here (deploy/images/build-local.sh): Debian bookworm's python3.11 in a
# virtual environment at /opt/python, first on PATH, so that `python` and `pip` are what the
# official python:3.11-slim-bookworm image gives the Dockerfile (Debian's own interpreter
# refuses `pip install` outside a venv, PEP 668).
ARG DEBIAN_IMAGE
FROM ${DEBIAN_IMAGE}
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
       python3.11 python3.11-venv \
    && rm -rf /var/lib/apt/lists/* \
    && python3.11 -m venv /opt/python \
    && ln -s /opt/python/bin/python /usr/local/bin/python
ENV PATH=/opt/python/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    LANG=C.UTF-8
CMD ["python"]
