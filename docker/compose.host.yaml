# compose.yaml on the host's network instead of a bridge (machines where bridges are not
# wanted, and CI): every service on the host's loopback, nothing listening beyond 127.0.0.1.
# A whole file, not an override: Compose v1 (Debian's) cannot drop compose.yaml's published
# ports, which host networking refuses. tests/test_docker.py keeps the two files in step.
#   docker-compose -f docker/compose.host.yaml up
x-build: &build
  context: ..
  dockerfile: docker/Dockerfile
  args:
    BASE: ${FLYINGHAND_BASE_IMAGE:-python:3.11-slim-bookworm}

services:
  onboard:
    image: flyinghand/onboard
    build: { <<: *build, target: onboard }
    command: ["--backend", "twin", "--clock", "realtime", "--listen", "tcp/127.0.0.1:7447", "--camera-nice", "10"]
    network_mode: host
    # The loop takes SCHED_FIFO (as on the vehicle): at normal priority the ground and the
    # cameras' renderers share its core and it drops ticks. CAP_SYS_NICE lets the image's
    # python-rt take it. Where the kernel budgets real-time time per cgroup (cgroup v1), the
    # container needs a share too: docker/ci.sh sets it (and dockerd's --cpu-rt-runtime).
    cap_add: [SYS_NICE]
    cpu_rt_runtime: ${FLYINGHAND_CPU_RT_RUNTIME:-0ms}
  ground:
    image: flyinghand/ground
    build: { <<: *build, target: ground }
    command: ["ground", "--connect", "tcp/127.0.0.1:7447", "--host", "127.0.0.1", "--port", "8080"]
    network_mode: host
    depends_on: { onboard: { condition: service_healthy } }
  test:
    profiles: ["test"]
    image: flyinghand/ground
    entrypoint: ["python", "-m", "flyinghand.groundstation.flightcheck"]
    command: ["--connect", "tcp/127.0.0.1:7447", "--track-s", "10", "--min-rate-hz", "90"]
    network_mode: host
    depends_on: { onboard: { condition: service_healthy } }
  demos:
    profiles: ["demos"]
    image: flyinghand/ground
    command: ["demos", "--task", "pick_and_place", "--episodes", "50", "--out", "/data/pick_and_place"]
    network_mode: host
    volumes: ["data:/data"]

volumes:
  data: {}
