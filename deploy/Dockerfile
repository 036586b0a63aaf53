# One image for the API (`lgbnd serve`, the default command) and the model workers (`lgbnd worker`).
# Build from the repository root:
#   docker build -f deploy/Dockerfile -t lgbnd:0.1.0 .                         # CPU (default)
#   docker build -f deploy/Dockerfile -t lgbnd:0.1.0-cuda \
#     --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu126 .     # CUDA (a cuXYZ index of this torch)
# What makes an image CUDA-capable is the torch wheel: the CUDA wheels bring their own CUDA runtime, so the
# python base image serves; a CUDA base image (BASE_IMAGE) alone leaves torch a CPU build. The host needs
# the NVIDIA driver and container toolkit; run the workers with --device cuda (docs/service.md, GPU).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

# torch: the pinned version from this wheel index. The default is the CPU index: PyPI's Linux wheel of
# the same version is a CUDA build of several GB on x86-64. "" installs from pip's own index (a mirror's choice).
ARG TORCH_SPEC="torch==2.13.0"
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG EXTRAS="[service]"  # the API and the workers are the service; add sim etc. with --build-arg EXTRAS=...

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    OMP_NUM_THREADS=1 \
    LGBND_MODELS_DIR=/app/models

# CUDA base images come without Python: add it (python:* images already have it)
RUN if ! command -v python3 >/dev/null 2>&1 || ! python3 -c "import venv, ensurepip" >/dev/null 2>&1; then \
        apt-get update && apt-get install -y --no-install-recommends python3 python3-venv python3-pip ca-certificates \
        && rm -rf /var/lib/apt/lists/*; \
    fi \
    && python3 -m venv /opt/venv \
    && pip install --upgrade pip

RUN if [ -n "$TORCH_INDEX_URL" ]; then pip install "$TORCH_SPEC" --index-url "$TORCH_INDEX_URL"; \
    else pip install "$TORCH_SPEC"; fi \
    && python -c "import torch; print('torch', torch.__version__, 'CUDA', torch.version.cuda or 'none: a CPU build')"

# the compiled CPU kernels (lgbnd/model/fused.py: the GNN's fused MLPs, 1.8-2x the eager GNN, and the step's
# neighbour search) need g++, ninja and the Python headers; CPU_KERNELS=0 leaves them out (the eager
# GNN runs; a smaller image)
ARG CPU_KERNELS=1
RUN if [ "$CPU_KERNELS" = "1" ]; then \
        apt-get update && apt-get install -y --no-install-recommends g++ ninja-build \
        && (python3 -c "import os, sys, sysconfig; sys.exit(not os.path.exists(sysconfig.get_paths()['include'] + '/Python.h'))" \
            || apt-get install -y --no-install-recommends python3-dev) \
        && rm -rf /var/lib/apt/lists/*; \
    fi

WORKDIR /app
# dependencies first (cached while only the code changes)
COPY client/pyproject.toml client/pyproject.toml
COPY pyproject.toml README.md ./
COPY client/lgbnd_types client/lgbnd_types
COPY client/lgbnd_client client/lgbnd_client
COPY lgbnd lgbnd
COPY service service
COPY models models
RUN pip install ./client && pip install ".${EXTRAS}" && lgbnd --help >/dev/null

RUN useradd --create-home --uid 10001 lgbnd && mkdir -p /var/lib/lgbnd/sessions && chown -R lgbnd /var/lib/lgbnd
USER lgbnd
ENV LGBND_SESSION_LOG_DIR=/var/lib/lgbnd/sessions
# built here for the build machine's CPU kind; a container on another CPU kind builds its own at the
# first checkpoint load (about half a minute; the kernels are compiled for the CPU they run on)
RUN if [ "$CPU_KERNELS" = "1" ]; then \
        python -c "from lgbnd.model.fused import cpu_kernels; print('compiled CPU kernels:', 'built' if cpu_kernels() else 'off')"; \
    fi
EXPOSE 8000
# the worker runs the same image with: lgbnd worker --redis $LGBND_REDIS_URL [--device cuda]
CMD ["lgbnd", "serve", "--host", "0.0.0.0", "--port", "8000"]
