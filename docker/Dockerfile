# One image for every idf service (server, sim, controllers). CPU by default; for the GPU server,
# run it with the NVIDIA container runtime (`--gpus all`): the torch/warp wheels carry CUDA.
#   docker build -f docker/Dockerfile -t idf .
FROM python:3.11-slim AS base
ENV PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
RUN apt-get update && apt-get install -y --no-install-recommends make && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/idf
COPY pyproject.toml README.md ./
COPY idf ./idf
COPY protocol ./protocol
COPY services ./services
RUN pip install uv==0.13.15 && uv pip install --system .
# Zenoh: services in different containers meet through the router (see compose.yaml).
ENTRYPOINT []
CMD ["idf-server", "--help"]
