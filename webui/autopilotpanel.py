"""The Autopilot folder: load an ACT policy, preview its plan, engage and disengage it.

Shared by every browser (like the telemetry plots): one policy flies one vehicle, and every
watcher should see what it is about to do. Only the browser holding control may load, engage
or disengage (the lease decides); e-stop still works from any browser. The handover itself —
inference thread, rate limiter, refusals — is ``groundstation.autopilot.handover``; the
station decides when the operator's touch takes control back.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import viser
from flyinghand.groundstation.autopilot.errors import PolicyError
from flyinghand.groundstation.autopilot.handover import Autopilot, AutopilotError
from flyinghand.groundstation.lease import ControlLease, LeaseError
from flyinghand.shared.extras import MissingExtra, missing_modules, require

Notify = Callable[[int, str, str], None]
"""(client id, title, body): tell one browser why its request did not happen."""
GHOST = (200, 80, 255)
"""The predicted chunk's colour: apart from target (red), achieved (blue), horizon (green)."""


def _segments(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, np.float32)
    if len(p) < 2:
        p = np.zeros((2, 3), np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def _import_torch() -> None:
    if not missing_modules("autopilot"):  # without the extra, loading says what to install
        import flyinghand.groundstation.autopilot.policy  # noqa: F401  (imports torch)


def load_policy(path: str):
    """``ACTPolicy.load``, imported only now: a station without an autopilot never imports
    torch. Inference gets half this machine's cores (``threads``): under ``flyinghand sim``
    the onboard loop and the twin's renderer share it."""
    try:
        require("autopilot", "the autopilot")
    except MissingExtra as exc:
        raise PolicyError(str(exc)) from exc
    from flyinghand.groundstation.autopilot.policy import ACTPolicy
    from flyinghand.groundstation.autopilot.threads import use_threads

    use_threads()
    policy = ACTPolicy.load(path)
    if policy.space.name != "ee":  # before Engage, not at the first inference
        raise PolicyError(
            f"{path} acts in {policy.space.name} space; the autopilot flies EE-space policies "
            "(joint space is the benchmark's baseline: flyinghand eval flies it)"
        )
    return policy


class AutopilotPanel:
    def __init__(
        self,
        server: viser.ViserServer,
        autopilot: Autopilot,
        lease: ControlLease,
        *,
        policy_path: str | Path | None,
        engage: Callable[[int], None],
        disengage: Callable[[str], None],
        notify: Notify,
    ) -> None:
        """``engage(client_id)`` raises ``AutopilotError`` or ``LeaseError`` to refuse;
        ``disengage(cause)`` hands back to the operator."""
        self.autopilot, self.lease, self.notify = autopilot, lease, notify
        self._engage, self._disengage = engage, disengage
        gui = server.gui
        with gui.add_folder("Autopilot", expand_by_default=policy_path is not None):
            self.path = gui.add_text(
                "policy", initial_value="" if policy_path is None else str(policy_path)
            )
            self.load_button = gui.add_button("Load policy", hint="a training run or its .pt")
            self.preview = gui.add_checkbox("Preview plan", initial_value=False)
            self.engage_button = gui.add_button("Engage autopilot", color="violet")
            self.disengage_button = gui.add_button("Disengage autopilot")
            self.status = gui.add_markdown("no policy loaded")
        self.ghost = server.scene.add_line_segments(
            "/autopilot/plan", _segments(np.zeros((2, 3))), colors=GHOST, thickness=0.012
        )
        self.ghost.visible = False
        if policy_path is not None:
            # Importing torch holds the GIL for a second or more: done now, before anything
            # flies, not at Load while tracking (the target sender would miss the onboard
            # target timeout and the vehicle would hold).
            threading.Thread(target=_import_torch, name="import-torch", daemon=True).start()
        self._ghost_chunk = -1
        self.last_result = ""
        self.load_button.on_click(lambda e: self._guarded(e.client_id, "load", self.load))
        self.engage_button.on_click(lambda e: self._guarded(e.client_id, "engage", engage))
        self.disengage_button.on_click(
            lambda e: self._guarded(
                e.client_id, "disengage", lambda cid: disengage(f"Disengage from browser {cid}")
            )
        )
        # The policy path and the preview are every browser's (viser's shared panel): a
        # watch-only browser's edit is put back, so the controller loads what it typed.
        self._accepted = {"path": self.path.value, "preview": self.preview.value}
        self.path.on_update(lambda e: self._shared_edit(e.client_id, "path", self.path))
        self.preview.on_update(lambda e: self._shared_edit(e.client_id, "preview", self.preview))

    def _shared_edit(self, client_id: int | None, name: str, handle) -> None:
        if client_id is not None and not self.lease.is_controller(client_id):
            handle.value = self._accepted[name]
            self.notify(client_id, "Autopilot", f"watch-only: the {name} is not yours to change")
            return
        self._accepted[name] = handle.value
        if name == "preview":
            self.autopilot.preview = bool(handle.value)

    def _guarded(self, client_id: int | None, what: str, act: Callable[[int], None]) -> None:
        if client_id is None:
            return
        try:
            self.lease.require_controller(client_id, f"the autopilot ({what})")
            act(client_id)
        except (LeaseError, AutopilotError, PolicyError) as e:
            self.notify(client_id, "Autopilot", str(e))

    def load(self, client_id: int) -> None:
        path = self.path.value.strip()
        if not path:
            raise PolicyError("type a policy path (a training run or its .pt) first")
        self.status.content = f"loading {path}..."
        try:
            policy = load_policy(path)
            self.autopilot.load(policy, path)
        except (PolicyError, AutopilotError) as e:
            self.last_result = f"not loaded: {e}"
            raise
        cams = ", ".join(policy.camera_names)
        self.last_result = f"loaded `{path}` (K={policy.cfg.chunk}, cameras {cams})"

    def show(self) -> None:
        """Status line and ghost trajectory (the UI loop, 30 Hz)."""
        ap = self.autopilot
        st = ap.status()
        parts = [f"**{st.state}**"]
        if st.infer_ms is not None:
            parts.append(f"inference {st.infer_ms:.0f} ms")
        parts.append(f"{st.chunks} chunks")
        if st.error:
            parts.append(f"error: {st.error}")
        if self.last_result:
            parts.append(self.last_result)
        self.status.content = " · ".join(parts)
        chunk = ap.latest_chunk()
        show = self.preview.value and chunk is not None
        if show and chunk.number != self._ghost_chunk:
            self._ghost_chunk = chunk.number
            self.ghost.points = _segments(chunk.actions[:, :3])
        if self.ghost.visible != show:
            self.ghost.visible = show
