# One image for every egoavatar service (the four stages and the gateway): the command
# `egoavatar-service NAME` picks it (docker-compose.yml, deploy/base). CPU by default; for CUDA, build with
#   --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu126 --build-arg ONNXRUNTIME=onnxruntime-gpu==1.31.1
# (same Python 3.11 base: the CUDA wheels of torch and onnxruntime-gpu carry their CUDA libraries; the
# host's driver comes in through the NVIDIA container toolkit, `gpus: all` in compose).
# Offline, from wheels in deploy/wheels (make compose-test fills it; see deploy/compose/compose-test.sh):
#   docker build --network none --build-arg WHEELS=1 --build-arg BASE=<a Debian bookworm image with python3-venv> ...
# The project is installed as a wheel (generated gRPC code and assets inside, setup.py) into /opt/egoavatar;
# the final stage has that virtual environment and nothing of the build.
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG ONNXRUNTIME=onnxruntime
ARG WHEELS=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml ./
COPY services/requirements.py services/
COPY deploy/wheels/ /wheels/
# the dependencies first (a layer that survives code changes): torch from its CPU index (or the wheels), then the rest
RUN python3 -m venv /opt/egoavatar \
    && if [ -n "${WHEELS}" ]; then set -- --no-index --find-links /wheels; torch="$*"; \
       else set --; torch="--index-url ${TORCH_INDEX}"; fi \
    && /opt/egoavatar/bin/pip install -q ${torch} torch==2.13.0 \
    && python3 services/requirements.py > /tmp/requirements.txt \
    && /opt/egoavatar/bin/pip install -q "$@" -r /tmp/requirements.txt \
    && if [ "${ONNXRUNTIME}" != "onnxruntime" ]; then \
         /opt/egoavatar/bin/pip uninstall -q -y onnxruntime && /opt/egoavatar/bin/pip install -q "$@" "${ONNXRUNTIME}"; fi
COPY setup.py README.md ./
COPY protos ./protos
COPY egoavatar ./egoavatar
COPY services ./services
COPY clients ./clients
COPY assets ./assets
# the numba kernels compiled once here (the committed sample through the pipeline); each container copies them
# into its NUMBA_CACHE_DIR at start (egoavatar.pipeline.warmup.seed_numba_cache) instead of compiling them again
RUN /opt/egoavatar/bin/pip install -q --no-deps --no-build-isolation . \
    && /opt/egoavatar/bin/pip check \
    && cd /tmp && NUMBA_CACHE_DIR=/opt/egoavatar/numba-cache OMP_WAIT_POLICY=PASSIVE /opt/egoavatar/bin/python -m egoavatar.pipeline.warmup

FROM ${BASE}
ENV PATH=/opt/egoavatar/bin:${PATH} PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 HOME=/tmp \
    NUMBA_CACHE_DIR=/tmp/numba EGOAVATAR_NUMBA_SEED=/opt/egoavatar/numba-cache
COPY --from=build /opt/egoavatar /opt/egoavatar
WORKDIR /tmp
USER 10001:10001
EXPOSE 50061 50062 50063 50064 8000 50051 9100
CMD ["egoavatar-service", "pose"]
