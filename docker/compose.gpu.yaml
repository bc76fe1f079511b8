# GPU override for compose.yaml; needs the NVIDIA container toolkit on the host (without it
# `docker compose up` fails: could not select device driver "nvidia" with capabilities: [[gpu]]).
#   docker compose -f docker/compose.yaml -f docker/compose.gpu.yaml up
services:
  idf-server:
    deploy:
      resources:
        reservations:
          devices: [{ driver: nvidia, count: all, capabilities: [gpu] }]
