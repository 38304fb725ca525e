# The simulated vehicle and its ground station, each in its own container:
#   docker compose -f docker/compose.yaml up --build        # then open the URL in ground's log
#   docker compose -f docker/compose.yaml --profile test run --rm test    # fly it: arm..land
#   docker compose -f docker/compose.yaml --profile demos run --rm demos  # scripted demos
# Ports are published on 127.0.0.1 only. Without bridges (CI): docker/compose.host.yaml instead.
x-build: &build
  context: ..
  dockerfile: docker/Dockerfile
  args:
    BASE: ${FLYINGHAND_BASE_IMAGE:-python:3.11-slim-bookworm}

services:
  onboard:
    image: flyinghand/onboard
    build: { <<: *build, target: onboard }
    command: ["--backend", "twin", "--clock", "realtime", "--listen", "tcp/0.0.0.0:7447", "--camera-nice", "10"]
    ports: ["127.0.0.1:7447:7447"]
    # The loop takes SCHED_FIFO (as on the vehicle): at normal priority the ground and the
    # cameras' renderers share its core and it drops ticks. CAP_SYS_NICE lets the image's
    # python-rt take it. Where the kernel budgets real-time time per cgroup (cgroup v1), the
    # container needs a share too: docker/ci.sh sets it (and dockerd's --cpu-rt-runtime).
    cap_add: [SYS_NICE]
    cpu_rt_runtime: ${FLYINGHAND_CPU_RT_RUNTIME:-0ms}
  ground:
    image: flyinghand/ground
    build: { <<: *build, target: ground }
    command: ["ground", "--connect", "tcp/onboard:7447", "--host", "0.0.0.0", "--port", "8080"]
    ports: ["127.0.0.1:8080:8080", "127.0.0.1:8081:8081"]  # the UI, its camera feeds
    depends_on: { onboard: { condition: service_healthy } }
  test:
    profiles: ["test"]
    image: flyinghand/ground
    entrypoint: ["python", "-m", "flyinghand.groundstation.flightcheck"]
    command: ["--connect", "tcp/onboard:7447", "--track-s", "10", "--min-rate-hz", "90"]
    depends_on: { onboard: { condition: service_healthy } }
  demos:
    profiles: ["demos"]
    image: flyinghand/ground
    command: ["demos", "--task", "pick_and_place", "--episodes", "50", "--out", "/data/pick_and_place"]
    volumes: ["data:/data"]

volumes:
  data: {}
