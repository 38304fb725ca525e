#!/usr/bin/env bash
# The compose sim, checked end to end (tests/test_docker.py runs it in CI): build both images,
# bring the stack up on the host's loopback, fly it (arm -> hover -> track 10 s -> land, state
# rate and EE error), check the UI answers, record one scripted demo into the volume and check
# the dataset, then bring everything down. Offline-capable: with no image registry reachable it
# builds the base image from a debootstrap'd Debian (cached under /var/cache/flyinghand).
# It installs docker.io, debootstrap and docker-compose if missing and starts dockerd (bridge
# off) if none runs, stopping the one it started. Needs root. Exit 0 only if everything passed.
set -euo pipefail
cd "$(dirname "$0")/.."
say() { echo "docker/ci.sh: $*"; }
t_start=$SECONDS
[ "$(id -u)" -eq 0 ] || { say "needs root (apt-get, dockerd)"; exit 1; }

pkgs=()
command -v dockerd >/dev/null || pkgs+=(docker.io)
command -v debootstrap >/dev/null || pkgs+=(debootstrap)
command -v docker-compose >/dev/null || pkgs+=(docker-compose)
if ((${#pkgs[@]})); then
  say "installing ${pkgs[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${pkgs[@]}" >/dev/null
fi

COMPOSE=(docker-compose -p flyinghand-ci -f docker/compose.host.yaml)
dockerd_pid=""
cleanup() {
  "${COMPOSE[@]}" --profile test --profile demos down -v --remove-orphans >/dev/null 2>&1 || true
  if [ -n "$dockerd_pid" ]; then
    kill "$dockerd_pid" 2>/dev/null || true
    wait "$dockerd_pid" 2>/dev/null || true
  fi
}
trap cleanup EXIT

# Where the kernel budgets real-time CPU time per cgroup (cgroup v1 with RT group scheduling),
# a container's SCHED_FIFO is refused unless dockerd hands its cgroup a budget and the container
# asks for a share (compose's cpu_rt_runtime): the onboard loop then runs at normal priority
# beside the ground and the cameras' renderers, and drops ticks (68-77 Hz state seen).
rt_dockerd=()
if [ -e /sys/fs/cgroup/cpu/cpu.rt_runtime_us ]; then
  rt_dockerd=(--cpu-rt-runtime=950000)
  export FLYINGHAND_CPU_RT_RUNTIME=900ms
fi
if ! docker info >/dev/null 2>&1; then
  # No default bridge: its 172.17.x addresses would be off-machine traffic here.
  dockerd --bridge=none --iptables=false --ip6tables=false "${rt_dockerd[@]}" \
    >/tmp/flyinghand-dockerd.log 2>&1 &
  dockerd_pid=$!
  for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 0.5; done
  if ! docker info >/dev/null 2>&1; then
    say "dockerd did not start (log /tmp/flyinghand-dockerd.log):"
    tail -20 /tmp/flyinghand-dockerd.log
    exit 1
  fi
fi
export DOCKER_BUILDKIT=0 COMPOSE_DOCKER_CLI_BUILD=0  # Debian's client has no buildx

for port in 7447 8080 8081; do
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
    say "port $port on 127.0.0.1 is taken: the host-network stack needs it"
    exit 1
  fi
done

base=python:3.11-slim-bookworm
if ! docker image inspect "$base" >/dev/null 2>&1 && ! timeout 30 docker pull -q "$base" >/dev/null 2>&1; then
  rootfs=/var/cache/flyinghand/bookworm-rootfs
  if [ ! -e "$rootfs/.flyinghand-complete" ]; then
    mirror=$(sed -n 's/^URIs: *\(http[^ ]*debian\)$/\1/p' /etc/apt/sources.list.d/debian.sources 2>/dev/null | head -1)
    mirror=${mirror:-http://deb.debian.org/debian}
    say "no registry: debootstrap bookworm from $mirror"
    rm -rf "$rootfs" && mkdir -p "$(dirname "$rootfs")"
    debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >/tmp/flyinghand-debootstrap.log 2>&1 \
      || { say "debootstrap failed:"; tail -20 /tmp/flyinghand-debootstrap.log; exit 1; }
    touch "$rootfs/.flyinghand-complete"
  fi
  tar -C "$rootfs" --exclude=./.flyinghand-complete -c . | docker import - local/bookworm:base >/dev/null
  docker build -q --network host -f docker/base.Dockerfile -t "$base" docker >/dev/null
  say "built $base locally from Debian's python3 (docker/base.Dockerfile)"
fi

# pip inside the build trusts what this machine's pip trusts (a TLS-intercepting proxy's CA).
cert=$(python3 -m pip config get global.cert 2>/dev/null || true)
cert=${PIP_CERT:-$cert}
if [ -n "$cert" ] && [ -s "$cert" ]; then cp "$cert" docker/extra-ca.crt; fi

t_build=$SECONDS
for target in onboard ground; do
  docker build -q --network host -f docker/Dockerfile --target "$target" -t "flyinghand/$target" . >/dev/null \
    || { say "building the $target image failed"; exit 1; }
done
build_s=$((SECONDS - t_build))
docker images --format '{{.Repository}} {{.Size}}' | grep '^flyinghand/' | sed 's/^/docker\/ci.sh: image /'
# The loop's timing rests on the MPC's QP: casadi's generic BLASFEO doubles the solve, and
# then the loop drops ticks beside the renderers. Where this CPU has AVX2+FMA, the image must
# have linked the fast build.
mpc_blas=$(docker run --rm --network none --entrypoint python flyinghand/onboard -m flyinghand.onboard.mpc.build)
say "onboard image's MPC: $mpc_blas"
if grep -qw avx2 /proc/cpuinfo && grep -qw fma /proc/cpuinfo && [[ "$mpc_blas" != *"AVX2 BLASFEO"* ]]; then
  say "this CPU has AVX2+FMA, but the onboard image's MPC links $mpc_blas"
  exit 1
fi

"${COMPOSE[@]}" up -d onboard ground >/dev/null
healthy=""
for _ in $(seq 120); do
  healthy=$(docker inspect --format '{{.State.Health.Status}}' \
    "$("${COMPOSE[@]}" ps -q ground)" 2>/dev/null || true)
  [ "$healthy" = healthy ] && break
  sleep 1
done
if [ "$healthy" != healthy ]; then
  say "the ground station did not become healthy ($healthy); logs:"
  "${COMPOSE[@]}" logs --tail 30 onboard ground
  exit 1
fi
code=$(python3 -c "import urllib.request as u; print(u.urlopen('http://127.0.0.1:8080/', timeout=5).status)")
[ "$code" = 200 ] || { say "the UI answered HTTP $code"; exit 1; }
say "stack up: onboard healthy (state over Zenoh), UI HTTP 200 on 127.0.0.1:8080"

# The log read whole first: `logs | grep -q` under pipefail fails when grep's early exit
# breaks the pipe (SIGPIPE) before logs has written everything.
onboard_log=$("${COMPOSE[@]}" logs --no-color onboard)
if ! grep -q "control loop at SCHED_FIFO" <<<"$onboard_log"; then
  say "the onboard loop did not get SCHED_FIFO (a dockerd not started here needs ${rt_dockerd[*]:-no flag}); onboard's log:"
  "${COMPOSE[@]}" logs --tail 20 onboard
  exit 1
fi
if ! "${COMPOSE[@]}" --profile test run --rm test; then
  say "the flight check failed; onboard's log:"
  "${COMPOSE[@]}" logs --tail 40 onboard
  exit 1
fi
"${COMPOSE[@]}" --profile demos run --rm demos \
  demos --task pick_and_place --episodes 1 --out /data/pick_and_place >/dev/null
"${COMPOSE[@]}" --profile demos run --rm demos dataset check /data/pick_and_place
say "passed: images built in ${build_s} s, all in $((SECONDS - t_start)) s"
