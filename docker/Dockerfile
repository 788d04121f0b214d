# cvfl: one image for the MEC server (cvfl-server) and the vehicles (cvfl-vehicle).
#
#   docker build -f docker/Dockerfile -t cvfl .          (from the repository root)
#   docker run --rm cvfl cvfl-server --help
#
# Layers from the least to the most often changed: the CPU build of PyTorch, then
# cvfl's dependencies (read from pyproject.toml, pinned by the lock), then cvfl's sources; editing
# the code rebuilds only the last layer. No data set is baked in: mount one
# read-only at /data (compose.yaml does) and pass --data-dir /data.
#
# Two build arguments, for machines without Docker Hub or the PyTorch index (docs/docker.md,
# "Building the image: online and offline"); their defaults are the online build:
#   BASE_IMAGE   an image with Python 3.11, `python` and pip on PATH (default python:3.11-slim)
#   TORCH_INDEX  the index torch comes from (default the CPU index); empty: the torch
#                2.13.0 wheel in TORCH_WHEELS, a directory of the build context (default
#                docker/wheels, empty unless you put the wheel there), its dependencies
#                from pip's default index
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# PyTorch first, from its CPU-only index: the default index would resolve the CUDA
# build (gigabytes). 2.13.0 is the version the project is tested with; the
# constraint file keeps any later install from moving it.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_WHEELS=docker/wheels
COPY ${TORCH_WHEELS}/ /tmp/torch-wheels/
RUN if [ -n "$TORCH_INDEX" ]; then pip install --index-url "$TORCH_INDEX" "torch==2.13.0"; \
    else pip install /tmp/torch-wheels/torch-2.13.0[+-]*.whl; fi \
    && rm -rf /tmp/torch-wheels \
    && echo "torch==2.13.0" > /etc/pip-constraints.txt
ENV PIP_CONSTRAINT=/etc/pip-constraints.txt

WORKDIR /src
# Dependencies from pyproject.toml only, at the lock's versions (requirements/lock.txt, as
# the README's set-up installs them), so this layer survives source edits.
COPY pyproject.toml ./
COPY requirements/lock.txt requirements/
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt -c requirements/lock.txt \
    && rm /tmp/requirements.txt

COPY README.md ./
COPY cvfl/ cvfl/
RUN pip install --no-deps . \
    && useradd --create-home --uid 10001 --user-group cvfl \
    && mkdir -p /runs /data \
    && chown cvfl:cvfl /runs \
    && install -d -m 0700 -o cvfl -g cvfl /pki

# Runs write under /runs, `cvfl certs` under /pki (compose.yaml): a named volume mounted
# there starts with this owner (and /pki's mode 0700, the keys' directory).
WORKDIR /runs
USER cvfl

# 50051: the MEC server's gRPC port; 50052: a vehicle's V2V service (compose.yaml).
EXPOSE 50051 50052

# grpc.health.v1 Check of CVFL_HEALTH_SERVICE on the plaintext health port CVFL_HEALTH_PORT
# of this container's loopback (--health-listen 127.0.0.1:50060, docs/ops.md): healthy when
# SERVING. The server's default name, cvfl.v1.Mec/Join, is SERVING while vehicles may join
# (compose's vehicles wait for it); compose sets a vehicle's "" (SERVING once it joined).
# With CVFL_HEALTH_PORT empty, only a check that the main process is alive.
ENV CVFL_HEALTH_PORT=50060 \
    CVFL_HEALTH_SERVICE=cvfl.v1.Mec/Join
HEALTHCHECK --interval=5s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, sys; p = os.environ.get('CVFL_HEALTH_PORT', ''); sys.exit(os.kill(1, 0)) if not p else None; import grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; r = g.HealthStub(grpc.insecure_channel('127.0.0.1:' + p)).Check(h.HealthCheckRequest(service=os.environ.get('CVFL_HEALTH_SERVICE', '')), timeout=2); sys.exit(r.status != h.HealthCheckResponse.SERVING)"]

# One image, three entry points: compose.yaml runs `cvfl certs ...`, `cvfl-server ...` or `cvfl-vehicle ...`.
CMD ["cvfl-server", "--help"]
