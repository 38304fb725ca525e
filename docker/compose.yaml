# docker compose -f docker/compose.yaml up
# The onboard twin listens on Zenoh port 7447 inside the compose network; the ground
# station service joins it once the UI lands (see groundstation/README.md).
services:
  onboard:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["onboard", "--backend", "twin", "--clock", "realtime",
              "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]
      interval: 5s
      retries: 12
