"""The MuJoCo twin: the simulated vehicle behind the ``Backend`` interface."""

import os

# Must be set before mujoco is first imported: there is no display, render offscreen with EGL.
os.environ.setdefault("MUJOCO_GL", "egl")
