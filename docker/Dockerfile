# syntax=docker/dockerfile:1
# HyNN-Locate images, built from the repository root:
#   docker build -f docker/Dockerfile --target train   -t hynn-locate:train .
#   docker build -f docker/Dockerfile --target runtime -t hynn-locate:runtime .
# `train` carries PyTorch (synthesis, training, the simulator and its report); `runtime` is the
# slim serving image: ONNX Runtime, FastAPI and the Kalman filter, no PyTorch.

ARG PYTHON_VERSION=3.11

FROM python:${PYTHON_VERSION}-slim-bookworm AS source
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY csi ./csi
COPY model_export ./model_export
COPY service ./service
COPY simulator_client ./simulator_client
COPY hynn ./hynn
RUN useradd --create-home --uid 10001 hynn

FROM source AS train
# Versions are pinned (torch exactly) in pyproject.toml, which pip reads for the local project.
# hadolint ignore=DL3013
RUN pip install ".[train,sim]" \
    && mkdir -p /data /models /results \
    && chown hynn:hynn /data /models /results
USER 10001
ENV MPLBACKEND=Agg
CMD ["hynn", "--help"]

FROM source AS runtime
# hadolint ignore=DL3013
RUN pip install ".[serve]" \
    && mkdir -p /models \
    && chown hynn:hynn /models
USER 10001
ENV HYNN_MODELS=/models
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"]
CMD ["hynn", "serve", "--host", "0.0.0.0", "--port", "8000", "--models", "/models"]
