# The whole system on one host: a Zenoh router, the IDF server (CPU Warp), the simulator and the
# QP-IK controller. Every service connects to the router in client mode.
#   docker compose -f docker/compose.yaml up
# On a host with the NVIDIA container toolkit, give the server the GPUs with the override file:
#   docker compose -f docker/compose.yaml -f docker/compose.gpu.yaml up
x-idf: &idf
  image: idf:latest
  build: { context: .., dockerfile: docker/Dockerfile }
  restart: unless-stopped
  depends_on: [router]

services:
  router:
    image: idf:latest
    command: ["python", "-m", "protocol.router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]
  idf-server:
    <<: *idf
    command: ["idf-server", "--mode", "client", "--connect", "tcp/router:7447", "--device", "auto"]
  sim:
    <<: *idf
    command: ["idf-sim", "--mode", "client", "--connect", "tcp/router:7447", "--scenario", "fig2"]
  controller:
    <<: *idf
    command: ["idf-controller", "qp-ik", "--mode", "client", "--connect", "tcp/router:7447"]
