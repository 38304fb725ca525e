# The simulated stack as two images, one Dockerfile:
#   --target onboard  the MuJoCo twin + onboard service (flyinghand-onboard): no torch, no viser
#   --target ground   the ground station web UI (flyinghand ground); AUTOPILOT=1 adds torch (CPU)
# Build from the repository root:  docker build -f docker/Dockerfile --target onboard .
ARG BASE=python:3.11-slim-bookworm

FROM ${BASE} AS runtime
# Mesa for headless EGL rendering of the cameras (software: no GPU in a container by default).
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 \
      gcc libc6-dev libcap2-bin \
 && rm -rf /var/lib/apt/lists/*
# An extra CA bundle for networks whose TLS to the package index goes through their own CA:
# put it at docker/extra-ca.crt (git-ignored) before building; without it nothing changes.
COPY pyproject.toml docker/extra-ca.cr[t] /tmp/ca/
RUN if [ -s /tmp/ca/extra-ca.crt ]; then \
      cat "$(python -c 'import pip._vendor.certifi as c; print(c.where())')" /tmp/ca/extra-ca.crt \
        > /etc/ssl/flyinghand-pip-ca.pem; \
    else \
      cp "$(python -c 'import pip._vendor.certifi as c; print(c.where())')" /etc/ssl/flyinghand-pip-ca.pem; \
    fi \
 && rm -rf /tmp/ca
ENV PIP_CERT=/etc/ssl/flyinghand-pip-ca.pem PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl PYTHONUNBUFFERED=1
RUN useradd --create-home --uid 1000 flyer
WORKDIR /opt/flyinghand

FROM runtime AS onboard
# Dependencies first (their layer survives source edits), pinned in pyproject.toml alone.
COPY pyproject.toml docker/requirements.py ./
RUN python requirements.py > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt && rm /tmp/requirements.txt requirements.py
COPY README.md ./
COPY shared shared
COPY onboard onboard
COPY groundstation groundstation
COPY webui webui
RUN pip install --no-deps . && rm -rf build *.egg-info
# python-rt: the interpreter with CAP_SYS_NICE as a file capability, so the loop (run as a user)
# can take SCHED_FIFO where the container is granted the capability (onboard-entrypoint.sh).
COPY docker/onboard-entrypoint.sh /usr/local/bin/flyinghand-onboard-entrypoint
RUN py=$(command -v python) \
 && cp "$(readlink -f "$py")" "$(dirname "$py")/python-rt" \
 && setcap cap_sys_nice+ep "$(dirname "$py")/python-rt"
USER flyer
# The MPC's C code is generated and compiled once per model (cached in the user's home), linked
# against the AVX2 BLASFEO where the CPU has it (fetched into that cache): with casadi's generic
# one the solve took 5.3 ms, not 2.7, a tick 7.7 of the 10 ms period, so a short stall's
# catch-up ran on for tens of ticks (the flight check saw the loop at 86-95 Hz).
RUN python -m flyinghand.onboard.mpc.build --fetch \
 && python -c "from flyinghand.onboard.controllers import make_controller as m; from flyinghand.shared.vehicle import load_vehicle_params as p; m('mpc', p())"
EXPOSE 7447
HEALTHCHECK --interval=5s --timeout=6s --start-period=60s --retries=6 \
  CMD ["python", "-m", "flyinghand.onboard.health", "--connect", "tcp/127.0.0.1:7447"]
ENTRYPOINT ["flyinghand-onboard-entrypoint"]
CMD ["--backend", "twin", "--clock", "realtime", "--listen", "tcp/0.0.0.0:7447"]

FROM runtime AS ground
ARG AUTOPILOT=0
COPY pyproject.toml docker/requirements.py ./
RUN if [ "$AUTOPILOT" = 1 ]; then \
      python requirements.py --extra ground --extra autopilot > /tmp/requirements.txt \
      && pip install --extra-index-url https://download.pytorch.org/whl/cpu -r /tmp/requirements.txt; \
    else \
      python requirements.py --extra ground > /tmp/requirements.txt \
      && pip install -r /tmp/requirements.txt; \
    fi \
 && rm /tmp/requirements.txt requirements.py
COPY README.md ./
COPY shared shared
COPY onboard onboard
COPY groundstation groundstation
COPY webui webui
RUN pip install --no-deps . && rm -rf build *.egg-info \
 && mkdir /data && chown flyer /data  # a volume mounted here starts as the user's
USER flyer
# The twin's MPC (demos, eval in lockstep), built as in the onboard image.
RUN python -m flyinghand.onboard.mpc.build --fetch \
 && python -c "from flyinghand.onboard.controllers import make_controller as m; from flyinghand.shared.vehicle import load_vehicle_params as p; m('mpc', p())"
EXPOSE 8080 8081
HEALTHCHECK --interval=5s --timeout=4s --start-period=30s --retries=6 \
  CMD ["python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8080/', timeout=3)"]
ENTRYPOINT ["flyinghand"]
CMD ["ground", "--connect", "tcp/127.0.0.1:7447", "--host", "0.0.0.0", "--port", "8080"]
