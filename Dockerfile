# nhuman prediction service: HTTP on 8000, gRPC on 50051, the shipped default model inside.
#
#   podman build --format docker -t nhuman:0.1.0 .   # or docker build; python:3.11-slim base
#   podman run --init -p 8000:8000 -p 50051:50051 nhuman:0.1.0
#
# BASE_IMAGE may be any Debian-like image with python3 (3.11) and its venv module;
# `make image-test` builds on a debootstrap'd bookworm. Wheels are taken from
# build/wheelhouse/ when it exists (an offline, reproducible build: `pip download` on the
# host fills it), else from PyPI, with torch 2.13.0 from the PyTorch CPU index.
ARG BASE_IMAGE=python:3.11-slim

# --- build: a virtual environment with the project and its dependencies -----------------
FROM ${BASE_IMAGE} AS build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
RUN python3 -m venv /opt/nhuman
COPY . /src
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
RUN if [ -d build/wheelhouse ]; then \
      /opt/nhuman/bin/pip install --no-index --find-links build/wheelhouse -c constraints.txt ./clients . ; \
    else \
      /opt/nhuman/bin/pip install --index-url "$TORCH_INDEX_URL" torch==2.13.0 \
      && /opt/nhuman/bin/pip install -c constraints.txt ./clients . ; \
    fi \
    && /opt/nhuman/bin/python -c "import torch, service.settings as s; assert torch.__version__.startswith('2.13.0'); print(s.default_model_path())"
# The C++ decoder loop (model/native/), compiled into /opt/nhuman/native (copied to the
# runtime stage with the environment) when the base image has a C++ compiler or apt can
# install one here (this stage only). Built from / so that the installed package is the one
# imported, for this machine's vector units (a runtime CPU without them gets the TorchScript
# loop). Without it the image serves with the TorchScript loop (GET /model says which).
ENV NHUMAN_NATIVE_DIR=/opt/nhuman/native
WORKDIR /
# hadolint ignore=DL3008
RUN if ! command -v c++ >/dev/null; then \
      (apt-get update -q && apt-get install -y -q --no-install-recommends g++ && rm -rf /var/lib/apt/lists/*) \
        || echo "no C++ compiler to be had"; \
    fi; \
    /opt/nhuman/bin/python -m model.native || echo "no native decoder: the image serves with the TorchScript loop"

# --- runtime: the environment only, as a non-root user ---------------------------------
FROM ${BASE_IMAGE} AS runtime
ENV PATH=/opt/nhuman/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    NHUMAN_NATIVE_DIR=/opt/nhuman/native \
    NHUMAN_HOST=0.0.0.0 \
    NHUMAN_HTTP_PORT=8000 \
    NHUMAN_GRPC_PORT=50051 \
    MALLOC_ARENA_MAX=4 \
    GLIBC_TUNABLES=glibc.malloc.mmap_threshold=4194304:glibc.malloc.trim_threshold=67108864
RUN groupadd --system --gid 10001 nhuman \
    && useradd --system --uid 10001 --gid 10001 --no-create-home --shell /usr/sbin/nologin nhuman
COPY --from=build /opt/nhuman /opt/nhuman
USER 10001:10001
WORKDIR /tmp
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
CMD ["nhuman", "serve"]
