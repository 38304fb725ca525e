# The simulated stack: MuJoCo twin + onboard service (and, later, the ground station).
FROM python:3.11-slim-bookworm
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/flyinghand
COPY pyproject.toml README.md ./
COPY shared shared
COPY onboard onboard
COPY groundstation groundstation
COPY webui webui
RUN pip install --no-cache-dir '.[autopilot]'
ENV MUJOCO_GL=egl
ENTRYPOINT ["flyinghand"]
CMD ["sim", "--listen", "tcp/0.0.0.0:7447"]
