# One image for every egoavatar service (the stage services and the gateway); the compose file and
# the Kubernetes manifests pick the service by its command. CPU by default; for CUDA, build with
#   --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu126 --build-arg ONNXRUNTIME=onnxruntime-gpu==1.31.1
# (same Python 3.11 base: the CUDA wheels of torch and onnxruntime-gpu carry their CUDA libraries; the
# host's driver comes in through the NVIDIA container toolkit, `gpus: all` in compose)
ARG BASE=python:3.11-slim
FROM ${BASE}
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG ONNXRUNTIME=onnxruntime
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
RUN pip install --index-url ${TORCH_INDEX} torch==2.13.0
COPY pyproject.toml README.md ./
COPY egoavatar ./egoavatar
COPY protos ./protos
COPY services ./services
COPY assets ./assets
RUN pip install . && python protos/generate.py \
    && if [ "${ONNXRUNTIME}" != "onnxruntime" ]; then pip uninstall -y onnxruntime && pip install "${ONNXRUNTIME}"; fi
RUN useradd --uid 10001 --create-home egoavatar
USER 10001
EXPOSE 50061 50062 50063 50064 8000 50051 9100
CMD ["python", "services/pose/server.py"]
