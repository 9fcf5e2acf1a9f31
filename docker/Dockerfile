# CAPE planning server, CPU image. Build from the repository root:
#   docker build -f docker/Dockerfile -t cape:cpu .
#   docker run -p 8000:8000 cape:cpu
FROM python:3.11-slim

# A CPU-only torch wheel keeps the image small (the default wheel bundles CUDA libraries).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HF_HUB_OFFLINE=1 \
    CAPE_HOST=0.0.0.0 \
    CAPE_PORT=8000 \
    CAPE_DEVICE=cpu

WORKDIR /app
RUN pip install --index-url "${TORCH_INDEX}" torch==2.13.0

COPY pyproject.toml README.md ./
COPY cape ./cape
COPY service ./service
COPY clients/python ./clients/python
COPY sims ./sims
# The project itself (cape_client and cape_sims included): its dependency versions are pinned in
# pyproject.toml.
# hadolint ignore=DL3013
RUN pip install ".[serve]" \
    && useradd --create-home --uid 10001 cape \
    && mkdir -p /models \
    && chown cape /models

# Mount another checkpoint at /models and select it with CAPE_CHECKPOINT=/models/<file>.safetensors, or
# serve several by name: CAPE_CHECKPOINTS=pusht=/models/a.safetensors,arm=/models/b.safetensors (the first is
# the default); unset, the server runs the bundled models (cape.BUNDLED_MODELS: the PushT model, learned from
# pixels and the pusher's xy, as "pusht", the default, and the Meta-World arm model as "arm").
VOLUME ["/models"]
USER 10001
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('CAPE_PORT', '8000') + '/healthz', timeout=4)"]
ENTRYPOINT ["cape", "serve"]
