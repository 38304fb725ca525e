"""The EE-target gizmo: draggable only in the view of the browser that holds control.

Every browser sees the target as a plain frame at ``/target`` in the shared scene. The browser
holding the control lease has, under the same name in its own scene (viser's per-client
scope, which wins over the shared one in that browser only), the draggable transform controls.
The gizmo moves with the lease: a take-over removes it from the old holder's view and adds it to
the new one's; a disconnect removes it.

Why not one shared gizmo: a watch-only browser could drag it, and each of its moves was answered
with a reset to the commanded target, which every page then re-rendered while the drag went on.
On a 2-core machine with two software-rendering pages one 3 s drag took 150 s (the browser's
mouse moves waited 2-8 s each) and the controlling page froze with it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np
import viser

NAME = "/target"
"""Scene name of the target: a frame in the shared scene, the gizmo in the holder's scope."""


def owner_scope(client_id: int) -> str:
    """The ``owner`` a browser's own scene stamps on its messages (viser's per-client scope id):
    a scripted ``TransformControlsUpdateMessage`` for the gizmo must carry it."""
    return str(client_id)


class TargetGizmo:
    def __init__(
        self,
        server: viser.ViserServer,
        on_update: Callable[[viser.TransformControlsEvent], None],
        *,
        scale: float,
        position: tuple[float, float, float],
    ) -> None:
        self._server = server
        self._on_update = on_update
        self._scale = scale
        self._pos = _floats(position)
        self._wxyz = (1.0, 0.0, 0.0, 0.0)
        self._lock = threading.Lock()
        self._handle: viser.TransformControlsHandle | None = None
        self.holder: int | None = None
        """The browser whose view has the gizmo (None: nobody's)."""
        self._frame = server.scene.add_frame(
            NAME, axes_length=0.6 * scale, axes_radius=0.01, position=self._pos
        )

    def attach(self, client_id: int | None) -> None:
        """Give the gizmo to this browser's view (None: to nobody), taking it from the last."""
        with self._lock:
            if client_id == self.holder and (client_id is None or self._handle is not None):
                return
            old, self._handle, self.holder = self._handle, None, client_id
            if old is not None:
                old.remove()
            client = None if client_id is None else self._server.get_clients().get(client_id)
            if client is None:
                return
            handle = client.scene.add_transform_controls(
                NAME, scale=self._scale, position=self._pos, wxyz=self._wxyz, line_width=2.0
            )
            handle.on_update(self._on_update)
            self._handle = handle

    @property
    def position(self) -> np.ndarray:
        """Where the gizmo is: as the holder dragged it, else as last set."""
        h = self._handle
        return np.array(h.position if h is not None else self._pos, float)

    @property
    def wxyz(self) -> np.ndarray:
        h = self._handle
        return np.array(h.wxyz if h is not None else self._wxyz, float)

    def show(self, pos, wxyz) -> None:
        """Put the target, frame and gizmo, here (values already there are not sent again)."""
        pos, wxyz = _floats(pos), _floats(wxyz)
        with self._lock:
            self._mark(pos, wxyz)
            h = self._handle
            if h is not None and (_floats(h.position) != pos or _floats(h.wxyz) != wxyz):
                h.position, h.wxyz = pos, wxyz

    def mark(self, pos, wxyz) -> None:
        """Move only the frame every browser sees (not the gizmo the holder may be dragging)."""
        with self._lock:
            self._mark(_floats(pos), _floats(wxyz))

    def _mark(self, pos: tuple[float, ...], wxyz: tuple[float, ...]) -> None:
        if (pos, wxyz) != (self._pos, self._wxyz):
            self._pos, self._wxyz = pos, wxyz
            self._frame.position, self._frame.wxyz = pos, wxyz


def _floats(v) -> tuple[float, ...]:
    return tuple(float(x) for x in v)
