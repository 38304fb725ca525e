# docker compose -f docker/compose.yaml up                  # twin + ground station UI
# docker compose -f docker/compose.yaml --profile demos run demos   # scripted demos to ./data
# The onboard twin listens on Zenoh port 7447 inside the compose network; the ground station
# connects to it and serves the UI on 127.0.0.1:8080 (the token is printed in its log).
services:
  onboard:
    build: { context: .., dockerfile: docker/Dockerfile }
    entrypoint: ["flyinghand-onboard"]
    command: ["--backend", "twin", "--clock", "realtime", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]
      interval: 5s
      retries: 12
  ground:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["ground", "--connect", "tcp/onboard:7447", "--host", "0.0.0.0", "--port", "8080"]
    ports: ["127.0.0.1:8080:8080", "127.0.0.1:8081:8081"]  # the UI, its camera feeds
    depends_on: { onboard: { condition: service_healthy } }
  demos:
    profiles: ["demos"]
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["demos", "--task", "pick_and_place", "--episodes", "50", "--out", "/data/pick_and_place"]
    volumes: ["../data:/data"]
