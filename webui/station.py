"""The ground station's web UI: one viser server, one Zenoh link, one control lease.

Shared by every browser: the 3D scene, the camera feeds, the status line. Per browser: the
control panel (token, take-over, modes, e-stop), because viser widgets are shared state and a
token typed into a shared field would show in every browser. The logic the panel obeys lives
in ``flyinghand.groundstation`` (lease, cockpit, teleop); this module only wires it.

Browser glue (the one place this relies on viser internals, pinned at viser 1.1.1 and covered
by the browser tests): a script sent to each browser reads ``?token=`` from the page URL and
fills the panel's token field, polls ``navigator.getGamepads()`` into a hidden field, and maps
the Escape key to the e-stop button, and starts the page's camera worker (``camerafeed``),
which draws the vehicle's JPEGs, as they came, off the page's main thread.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser
from flyinghand.groundstation.arbiter import Idle, TargetArbiter, TargetLimits
from flyinghand.groundstation.autopilot.handover import (
    Autopilot,
    AutopilotError,
    HandoverConfig,
    link_snapshot,
    pad_touched,
)
from flyinghand.groundstation.cockpit import (
    OperatorLog,
    arm_readiness,
    battery_text,
    link_health,
    link_lost,
    operator_message,
    possible_requests,
    readiness_line,
    status_notice,
)
from flyinghand.groundstation.hostpad import HostGamepad
from flyinghand.groundstation.lease import ControlLease, LeaseError
from flyinghand.groundstation.link import Stream, VehicleLink
from flyinghand.groundstation.recorder import EpisodeRecording
from flyinghand.groundstation.sendclock import SendClock, stream_figures
from flyinghand.groundstation.telemetry import PLOTS, TelemetryHistory
from flyinghand.groundstation.teleop import (
    PadMapping,
    PadState,
    PressEdge,
    SenderClock,
    choose_pad,
)
from flyinghand.shared import messages as msg
from flyinghand.shared.limits import limits_mismatch
from flyinghand.shared.messages import Mode
from flyinghand.shared.pose import EEPose
from flyinghand.shared.rotations import matrix_to_quat, quat_to_matrix, rot_z, yaw_of
from flyinghand.shared.vehicle import VehicleParams
from flyinghand.webui.autopilotpanel import AutopilotPanel
from flyinghand.webui.camerafeed import PATH as FEED_PATH
from flyinghand.webui.camerafeed import WORKER_JS, CameraFeedServer
from flyinghand.webui.gizmo import TargetGizmo
from flyinghand.webui.playback import EpisodePlayback
from flyinghand.webui.recordpanel import HOTKEYS, RecordControls, RecordPanel
from flyinghand.webui.scene import GIZMO_SCALE, VehicleScene
from viser import _messages as viser_messages

_log = logging.getLogger(__name__)
CAMERAS = ("base", "ee")
MODE_COLOUR = {
    Mode.ESTOP: "red",
    Mode.LAND: "orange",
    Mode.HOLD: "yellow",
    Mode.TRACKING: "green",
    Mode.HOVER: "blue",
    Mode.DISARMED: "gray",
}
"""The mode badge's colour: red stop, amber attention, green tracking."""
PRIMARY_PARTS = 7
HELD_AT_CONTACT = "**tool blocked: held at the contact**"
"""Onboard's contact guard holds the tool at a surface it was driven into (``contact.py``)."""
HOLD = ("arm", "land", "disarm", "reset")
"""Mode requests whose button must be held (HOLD_S) to send: the ones that start or stop
the rotors or bring the vehicle down."""
HOLD_S = 1.0
NOTICE_S = 10.0
"""A notice under the buttons is cleared after this long (the popup goes after 5 s)."""
KEYBOARD_JOG = {
    "ArrowUp": (PadMapping().x, -1.0),
    "ArrowDown": (PadMapping().x, 1.0),
    "ArrowLeft": (PadMapping().y, -1.0),
    "ArrowRight": (PadMapping().y, 1.0),
    "PageUp": (PadMapping().z, -1.0),
    "PageDown": (PadMapping().z, 1.0),
    "q": (PadMapping().yaw, -1.0),
    "e": (PadMapping().yaw, 1.0),
}
"""The keyboard jog, as a pad's stick axes (the pad's signs: pushing up is -1): arrows move
the target forward/back/left/right, PageUp/PageDown up/down, Q/E yaw it, while Shift (the
deadman, like the right bumper) is held. At full deflection, the pad's top speed."""
"""Status parts in the bar at the top (mode, armed, link, control, EE, altitude); the rest
(rates, latency, errors, link health) go under the controls."""
PLOT_HZ = 4.0
"""Plots redraw at this rate: enough to read a trend, cheap for a software-rendered browser."""
_COLOURS = ("#e8590c", "#1c7ed6", "#2f9e44")

_BROWSER_GLUE = """
(() => {
  const send = (uuid, value) => {
    const m = window.__viserMutable;
    if (!m || !m.sendMessage) { setTimeout(() => send(uuid, value), 100); return; }
    m.sendMessage({type: "GuiUpdateMessage", uuid: uuid, updates: {value: value}});
  };
  const token = new URLSearchParams(window.location.search).get("token");
  if (token) send("%(token)s", token);
  if (window.__fhGlue) { clearInterval(window.__fhGlue.pad); }
  // The keyboard jog: held keys make a virtual pad reading (same mapping, same deadman).
  const JOG = %(jog_keys)s;  // key -> [axis, value]
  const held = window.__fhHeld || (window.__fhHeld = new Set());
  let keyboardPad = false;
  window.__fhGlue = {
    pad: setInterval(() => {
      if (document.hidden) return;  // a hidden tab sends nothing: the target freezes
      const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()) : [];
      const p = pads.find((g) => g && g.connected);
      let axes, buttons;
      if (p) {
        axes = Array.from(p.axes);
        buttons = Array.from(p.buttons).map((b) => !!(b && b.pressed));
      } else if (held.size || keyboardPad) {
        axes = [0, 0, 0, 0];
        buttons = new Array(17).fill(false);
        for (const k of held) if (JOG[k]) axes[JOG[k][0]] += JOG[k][1];
        buttons[%(deadman)d] = held.has("Shift");
        keyboardPad = held.size > 0;  // one reading after the last key is let go
      } else return;
      // t: sent at (ms): a backlog arrives stale, not fresh.
      send("%(pad)s", JSON.stringify({axes, buttons, t: performance.now()}));
    }, 20),
  };
  // Camera feeds: a Web Worker reads this browser's feed socket (webui/camerafeed.py),
  // decodes each JPEG and draws it into an OffscreenCanvas in the Cameras folder, so no step
  // of a frame waits for this (main) thread; it answers each drawn frame on its socket and
  // hands the records (camera, seq, capture ms, drawn ms) here in batches, for benchmarks.
  if (!window.__fhFeeds) {
    window.__fhFrames = [];
    const worker = new Worker(URL.createObjectURL(
      new Blob([%(feed_worker)s], {type: "text/javascript"})));
    worker.onmessage = (e) => {
      window.__fhFrames.push(...e.data);
      if (window.__fhFrames.length > 20000) window.__fhFrames.splice(0, 10000);
    };
    // The folder's placeholders come and go with React's renders: a canvas for each new one.
    let queued = false;
    const attach = () => {
      queued = false;
      for (const slot of document.querySelectorAll("[data-fh-camera]")) {
        if (slot.querySelector("canvas")) continue;
        const c = document.createElement("canvas");
        c.width = 640; c.height = 480;
        c.style.cssText = "width:100%%;display:block;background:#1a1b1e";
        slot.appendChild(c);
        const off = c.transferControlToOffscreen();
        worker.postMessage({camera: slot.dataset.fhCamera, canvas: off}, [off]);
      }
    };
    new MutationObserver(() => {
      if (!queued) { queued = true; setTimeout(attach, 100); }
    }).observe(document.body, {childList: true, subtree: true});
    window.__fhFeeds = {worker, attach};
  }
  window.__fhFeeds.worker.postMessage({
    url: `ws://${location.hostname}:%(feed_port)d/cameras?client=%(client_id)d`});
  window.__fhFeeds.attach();
  // Hold-to-confirm, timed in the page: pointer down on a hold button starts a 1 s fill on
  // it; reaching the end sends one "held", letting go early one "miss" with how long it was
  // held. (Timed in the station from a stream of hold events, a software-rendering page
  // delivered them 0.5 s apart and no hold confirmed.) Timed by the events' own stamps (when
  // the browser took the input), not by when a handler ran, which behind a busy main thread
  // can be back to back for a press held longer than 1 s.
  window.__fhGlue.holdButtons = %(hold_buttons)s;  // label -> mode request
  window.__fhGlue.held = "%(held)s";
  if (!window.__fhHolds) {
    window.__fhHolds = true;
    const css = document.createElement("style");
    const fill = (px) => `box-shadow: inset ${px}px 0 0 0 rgba(255,255,255,.55);`;
    css.textContent = `@keyframes fhHold { from { ${fill(0)} } to { ${fill(400)} } }` +
      " button.fh-holding { animation: fhHold %(hold_s)ss linear forwards; }";
    document.head.appendChild(css);
    let hold = null;
    const report = (what) => send(window.__fhGlue.held, `${what}@${performance.now()}`);
    const end = (e) => {
      if (!hold) return;
      const h = hold;
      hold = null;
      clearTimeout(h.timer);
      h.button.classList.remove("fh-holding");
      const s = (((e && e.timeStamp) || performance.now()) - h.t0) / 1000;
      if (h.fired) return;
      if (s >= %(hold_s)s) report(`held:${h.request}`);  // the timer was late: it counts
      else report(`miss:${h.request}:${s.toFixed(1)}`);
    };
    document.addEventListener("pointerdown", (e) => {
      const b = e.target && e.target.closest && e.target.closest("button");
      const request = b && window.__fhGlue.holdButtons[b.textContent.trim()];
      if (!request || b.disabled) return;
      end();
      hold = {button: b, request, t0: e.timeStamp || performance.now(), fired: false};
      b.classList.add("fh-holding");
      const h = hold;
      h.timer = setTimeout(() => { h.fired = true; report(`held:${request}`); }, %(hold_ms)d);
    }, true);
    for (const ev of ["pointerup", "pointercancel"]) document.addEventListener(ev, end, true);
  }
  window.__fhGlue.keys = %(keys)s;  // key -> button
  window.__fhGlue.anyKey = "%(any_key)s";
  if (!window.__fhKeys) {
    window.__fhKeys = true;
    const jogKey = (e) => (e.key.length === 1 ? e.key.toLowerCase() : e.key);
    window.addEventListener("keyup", (e) => window.__fhHeld.delete(jogKey(e)));
    window.addEventListener("blur", () => window.__fhHeld.clear());  // keys let go elsewhere
    window.addEventListener("keydown", (e) => {
      const target = e.target && e.target.tagName;
      if (e.key !== "Escape" && (target === "INPUT" || target === "TEXTAREA")) return;
      const k = jogKey(e);
      if (k === "Shift" || JOG[k]) {
        window.__fhHeld.add(k);
        if (k !== "Shift") e.preventDefault();  // arrows and page keys must not scroll
      }
      const uuid = window.__fhGlue.keys[e.key.length === 1 ? e.key.toLowerCase() : e.key];
      // Any other key is operator input too (it hands the vehicle back from the autopilot);
      // stamped, as the field fires only on a change.
      if (uuid) send(uuid, true);
      else if (!e.repeat) send(window.__fhGlue.anyKey, `${e.key}@${performance.now()}`);
    });
  }
})();
"""


@dataclass(frozen=True)
class InitialCamera:
    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float
    """Vertical field of view (rad): viser's default, three.js's 75 deg."""


INITIAL_CAMERA = InitialCamera(
    (-2.2, -2.0, 2.2), (0.5, 0.4, 0.9), (0.0, 0.0, 1.0), math.radians(75)
)
"""A new browser's 3D view: behind and above the vehicle's start, looking towards the task
table (the wall is on the far side)."""


@dataclass
class ClientPanel:
    """One browser's controls and what it last sent."""

    client: viser.ClientHandle
    role: viser.GuiMarkdownHandle
    readiness: viser.GuiMarkdownHandle
    token: viser.GuiInputHandle
    pad_field: viser.GuiInputHandle
    estop: viser.GuiButtonHandle
    notice: viser.GuiMarkdownHandle
    camera_line: viser.GuiMarkdownHandle
    pad: PadState | None = None
    pad_clock: SenderClock = field(default_factory=SenderClock)
    pad_estop: PressEdge = field(default_factory=PressEdge)
    record: RecordControls | None = None
    buttons: dict[str, viser.GuiButtonHandle] = field(default_factory=dict)
    """Mode request -> its button, enabled only while onboard would accept it."""
    take: viser.GuiButtonHandle | None = None
    """"Take control": shown to the browsers that do not have it."""
    numeric: dict[str, viser.GuiNumberHandle] = field(default_factory=dict)
    """x, y, z (m) and yaw (deg) of a typed target."""
    notice_at: float = 0.0


class GroundStation:
    def __init__(
        self,
        link: VehicleLink,
        params: VehicleParams,
        *,
        token: str,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = 30.0,
        host_pad: HostGamepad | None = None,
        recording: EpisodeRecording | None = None,
        task: str = "teleop",
        playback: str | Path | None = None,
        policy: str | Path | None = None,
        restart_vehicle: Callable[[], str] | None = None,
        feed_port: int | None = None,
    ) -> None:
        """``policy``: the Autopilot folder's policy path to start with (loaded on request).
        ``restart_vehicle``: starts the vehicle again (``flyinghand sim``'s twin) and says
        what it did; offered in the page while the link is lost. ``feed_port``: the camera
        feeds' port (default: the UI's + 1, or a free one if that is taken; ``feed_url`` says
        which)."""
        self.link = link
        self.params = params
        self.lease = ControlLease(token)
        self.safety = safety = params.limits
        """The limits this station holds its operator to: the vehicle must run with the same
        (``limits_problem``); they come from the vehicle parameter file both sides load."""
        self.period = 1.0 / rate_hz
        self.host_pad = host_pad
        """A pad on this host (SDL): drives the target for the controlling browser while that
        browser reports no pad of its own; its e-stop button works whoever has control."""
        self._host_estop = PressEdge()
        self.recording = recording
        self.live_monitor = None
        """``--rerun``: the vehicle served live in Rerun (``monitor.LiveMonitor``)."""
        self.record = None if recording is None else RecordPanel(recording, self.lease, task)
        self.pad_source = "none"
        self.sending_from_autopilot = False
        """Whether the target being sent now is the autopilot's (set before each send)."""
        self.server = viser.ViserServer(host=host, port=port, label="flyinghand ground station")
        self.host, self.port = host, self.server.get_port()
        feed_port = self.port + 1 if feed_port is None else feed_port
        self.feeds = _feed_server(self.link, host, feed_port)
        cam = self.server.initial_camera
        cam.position, cam.look_at = INITIAL_CAMERA.position, INITIAL_CAMERA.look_at
        cam.up, cam.fov = INITIAL_CAMERA.up, INITIAL_CAMERA.fov
        self.scene = VehicleScene(
            self.server.scene, params, (safety.workspace_lo, safety.workspace_hi)
        )
        if playback is None and recording is not None:
            playback = recording.writer.root
        self.playback = None if playback is None else EpisodePlayback(self.server, playback)
        gui = self.server.gui
        self.banner = gui.add_markdown("**connecting to the vehicle...**")
        self._restart_vehicle = restart_vehicle
        self.restart_button = gui.add_button("Restart the twin", color="orange", visible=False)
        self.restart_button.on_click(self._on_restart)
        # The mode as a large coloured badge (a button nobody can press), the status bar under it.
        # (Enabled, or it would be drawn greyed out whatever its colour; pressing it does nothing.)
        self.mode_badge = gui.add_button("no vehicle state", color="gray")
        self.status_line = gui.add_markdown("")
        self.messages = gui.add_markdown("")
        self.details_line = gui.add_markdown("")
        """Link and controller detail, under the controls (its length varies)."""
        # Camera images are per browser (created on connect, placed here, below the status
        # bar, the E-STOP and the messages): each browser gets frames at the pace it shows
        # them (FrameGate).
        self._camera_order = self.details_line.order
        self.history = TelemetryHistory()
        with gui.add_folder("Telemetry", expand_by_default=False):
            self.plots = {key: _add_plot(gui, key) for key in PLOTS}
        # The ACT autopilot: while engaged it, not the jog, sets the target that is sent.
        self.autopilot = Autopilot(
            lambda: link_snapshot(self.link),
            cfg=HandoverConfig(
                max_speed=safety.max_ref_speed,
                max_ang_speed=safety.max_ref_ang_speed,
                max_dt_s=self.period,
                workspace=(safety.workspace_lo, safety.workspace_hi),
            ),
        )
        self.autopilot_panel = AutopilotPanel(
            self.server,
            self.autopilot,
            self.lease,
            policy_path=policy,
            engage=self.engage_autopilot,
            disengage=self.hand_back,
            notify=lambda cid, t, b: self._notify_client(cid, t, b),
        )
        self._telemetry_seen = -1
        self._next_plot = 0.0
        self._status_seen = 0
        self._log = OperatorLog()
        self.panels: dict[int, ClientPanel] = {}
        self._lock = threading.Lock()
        self.arbiter = TargetArbiter(
            TargetLimits(
                safety.workspace_lo,
                safety.workspace_hi,
                safety.max_ref_speed,
                safety.max_ref_ang_speed,
                self.period,
            )
        )
        self.send_clock = SendClock(self.period)
        self._send_lock = threading.Lock()  # held only around one send: never by UI work
        self.last_gizmo_seq = -1
        self._gizmo_hint_at = -1e9
        """seq of the target sent for the newest gizmo update (for latency measurements)."""
        self.gizmo = TargetGizmo(
            self.server, self._on_gizmo, scale=GIZMO_SCALE, position=tuple(self.jog.pos)
        )
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ground-ui", daemon=True)
        # Targets go out from their own thread: drawing (scene updates, a new browser's first
        # sync) must never delay a command long enough for the onboard failsafe to trip.
        self._sender = threading.Thread(target=self._send_loop, name="ground-cmd", daemon=True)

    # --- lifecycle -------------------------------------------------------------------------
    @property
    def jog(self):
        """The operator's requested target (the arbiter's jog)."""
        return self.arbiter.jog

    @property
    def target_ready(self) -> bool:
        return self.arbiter.ready

    @property
    def feed_url(self) -> str:
        return f"ws://{self.host}:{self.feeds.port}{FEED_PATH}"

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/?token={self.lease.token}"

    def start(self) -> None:
        self.link.start_relay(self.period)
        self.autopilot.start()
        self._thread.start()
        self._sender.start()

    def close(self) -> None:
        self._stop.set()
        self.autopilot.close()
        for t in (self._thread, self._sender):
            if t.is_alive():
                t.join(timeout=2.0)
        if self.host_pad is not None:
            self.host_pad.close()
        if self.recording is not None:
            self.recording.close()  # an unfinished take is not part of the dataset
        if self.playback is not None:
            self.playback.stop()
        if self.live_monitor is not None:
            self.live_monitor.close()
        self.feeds.close()
        self.server.stop()

    # --- per-browser panel -----------------------------------------------------------------
    def _on_connect(self, client: viser.ClientHandle) -> None:
        g = client.gui
        with g.add_folder("Cameras", order=self._camera_order + 0.1):
            camera_line = g.add_markdown("cameras: connecting to the feeds...")
            for name in CAMERAS:  # the page's camera worker draws into these (camerafeed)
                g.add_html(_camera_slot(name))
        # At the top, above the feeds and folders: always in view, whatever is scrolled.
        estop = g.add_button("E-STOP (Esc)", color="red", order=self.status_line.order + 0.5)
        # The controls right under the status bar, messages and the feeds below them: at
        # 1280x720 mode, E-STOP and the mode buttons are in view together without scrolling,
        # and a new message never moves a button from under the operator's pointer.
        with g.add_folder("Control", order=self.status_line.order + 0.6):
            role = g.add_markdown("watch-only")
            token = g.add_text("control token", initial_value="")
            take = g.add_button("Take control", hint="replaces the browser that has control")
            buttons = {
                "arm": g.add_button("Arm + take off (hold 1 s)", color="green"),
                "track": g.add_button("Track target"),
                "hold": g.add_button("Hold"),
                "land": g.add_button("Land (hold 1 s)", color="orange"),
                "disarm": g.add_button("Disarm (hold 1 s)"),
                "reset": g.add_button("Reset e-stop (hold 1 s)"),
            }
            # Texts whose length varies go under the buttons: they never move a button.
            readiness = g.add_markdown("")
            notice = g.add_markdown("")
        # Precise moves: type the target, Go (shaped and clamped like a drag).
        with g.add_folder(
            "Go to a target", order=self.status_line.order + 0.7, expand_by_default=False
        ):
            numeric = {a: g.add_number(f"{a} (m)", 0.0, step=0.01) for a in ("x", "y", "z")}
            numeric["yaw"] = g.add_number("yaw (deg)", 0.0, step=1.0)
            fill = g.add_button("Fill in the current target")
            go = g.add_button("Go")
            g.add_markdown(
                "Keyboard: hold **Shift** (deadman) with the arrows (forward, back, left, "
                "right), PageUp/PageDown (up, down), Q/E (yaw)."
            )
        record = None
        if self.record is not None:
            record = self.record.add(g, client.client_id, lambda t, b: self._notify(panel, t, b))
        pad_field = g.add_text("gamepad", initial_value="", visible=False)
        key_field = g.add_text("key pressed", initial_value="", visible=False)
        held_field = g.add_text("hold confirmed", initial_value="", visible=False)
        panel = ClientPanel(
            client, role, readiness, token, pad_field, estop, notice,
            camera_line, record=record, buttons=buttons, take=take, numeric=numeric,
        )  # fmt: skip
        fill.on_click(lambda _: self._fill_numeric(panel))
        go.on_click(lambda _: self._go_numeric(panel))
        with self._lock:
            self.panels[client.client_id] = panel

        token.on_update(lambda _: self._acquire(panel, take_over=False))
        take.on_click(lambda _: self._acquire(panel, take_over=True))
        estop.on_click(lambda _: self._estop(f"e-stop from browser {client.client_id}"))
        for request in ("track", "hold"):
            buttons[request].on_click(lambda _, r=request: self._command(panel, r))
        held_field.on_update(lambda _: self._on_held(panel, held_field.value))
        pad_field.on_update(lambda _: self._on_pad(panel))
        key_field.on_update(lambda _: self._on_key(panel, key_field.value))
        glue = _BROWSER_GLUE % {
            "token": token._impl.uuid,
            "pad": pad_field._impl.uuid,
            "any_key": key_field._impl.uuid,
            "estop": estop._impl.uuid,
            "feed_worker": json.dumps(WORKER_JS),
            "feed_port": self.feeds.port,
            "client_id": client.client_id,
            "jog_keys": json.dumps(KEYBOARD_JOG),
            "hold_buttons": json.dumps({b.label: r for r, b in buttons.items() if r in HOLD}),
            "held": held_field._impl.uuid,
            "hold_s": f"{HOLD_S:g}",
            "hold_ms": round(HOLD_S * 1e3),
            "deadman": PadMapping().deadman,
            "keys": json.dumps(
                {"Escape": estop._impl.uuid}
                | (
                    {}
                    if record is None
                    else {k: record.buttons[a]._impl.uuid for k, a in HOTKEYS.items()}
                )
            ),
        }
        client._websock_connection.queue_message(viser_messages.RunJavascriptMessage(glue))

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self.panels.pop(client.client_id, None)
        self.lease.release(client.client_id)
        self.gizmo.attach(self.lease.holder)

    def _notify(self, panel: ClientPanel, title: str, body: str, *, error: bool = True) -> None:
        panel.notice.content = f"**{title}**: {body}"
        panel.notice_at = time.monotonic()
        panel.client.add_notification(
            title, body, auto_close_seconds=5.0, color="red" if error else "blue"
        )

    def _notify_client(self, client_id: int, title: str, body: str) -> None:
        panel = self.panels.get(client_id)
        if panel is not None:
            self._notify(panel, title, body)

    def _acquire(self, panel: ClientPanel, *, take_over: bool) -> None:
        before = self.lease.holder
        try:
            self.lease.acquire(panel.client.client_id, panel.token.value, take_over=take_over)
        except LeaseError as e:
            self._notify(panel, "Control", str(e))
            return
        self.gizmo.attach(self.lease.holder)
        if self.recording is not None and before not in (None, self.lease.holder):
            self.recording.event("takeover", f"browser {self.lease.holder} from {before}")
        # The browser with control drives a station that holds the vehicle's lease: where
        # another station holds it, "Take control" takes it over (that station is told).
        if take_over and not self.link.has_control:
            reply = self.link.take_control(take_over=True)
            if reply is None or not reply.granted:
                why = "the vehicle did not answer" if reply is None else reply.reason
                self._notify(panel, "Control", f"vehicle control not taken: {why}")

    def _other_station(self, state: object) -> str | None:
        """The other ground station that holds the vehicle's control lease, if one does."""
        holder = state.control if isinstance(state, msg.VehicleState) else ""
        if holder and (holder != self.link.station or self.link.control_lost):
            return holder
        return None

    def limits_problem(self) -> str | None:
        """Why this station will not command the vehicle (None: it will): the vehicle said it
        enforces other limits than the ones this station shapes its targets by, so targets
        the operator is shown as fine would be rejected or flown differently onboard."""
        info = self.link.info.latest
        if not isinstance(info, msg.VehicleInfo):
            return None  # an older or silent vehicle: its own checks still hold
        diff = limits_mismatch(self.safety, info.limits)
        if not diff:
            return None
        return (
            f"vehicle '{info.vehicle}' runs with other limits than this station "
            f"({'; '.join(diff)}): start the station with the vehicle's parameter file "
            "(--params). Only E-STOP is sent until then."
        )

    def _command(self, panel: ClientPanel, request: msg.ModeRequest) -> None:
        try:
            self.lease.require_controller(panel.client.client_id, f"'{request}'")
        except LeaseError as e:
            self._notify(panel, "Refused", str(e))
            return
        problem = self.limits_problem()
        if problem is not None and request != "estop":
            self._notify(panel, "Refused", problem)
            return
        self.hand_back(f"'{request}' pressed")
        if request == "arm":
            why = arm_readiness(*self._state(), True)
            if why is not None:
                self._notify(panel, "Will not arm", why)
                return
        if request == "track":
            self.start_tracking()
            return
        self.link.send_mode(request)

    def _fill_numeric(self, panel: ClientPanel) -> None:
        pose = self.arbiter.requested()
        for axis, v in zip("xyz", pose.pos, strict=True):
            panel.numeric[axis].value = round(float(v), 3)
        panel.numeric["yaw"].value = round(math.degrees(yaw_of(pose.R)), 1)

    def _go_numeric(self, panel: ClientPanel) -> None:
        """The typed target, checked when it is submitted: control, finite numbers, TRACKING."""
        try:
            self.lease.require_controller(panel.client.client_id, "a typed target")
        except LeaseError as e:
            self._notify(panel, "Refused", str(e))
            return
        values = {k: float(h.value) for k, h in panel.numeric.items()}
        bad = [k for k, v in values.items() if not math.isfinite(v)]
        if bad:
            self._notify(panel, "Target", f"not a number: {', '.join(bad)}")
            return
        self.hand_back("typed target")
        self._observe()
        pos = np.array([values["x"], values["y"], values["z"]])
        if not self.arbiter.request(pos, rot_z(math.radians(values["yaw"]))):
            self._notify(panel, "Target", "press Track target first", error=False)
            return
        self._show_gizmo()
        if self.arbiter.clamped:
            self._notify(panel, "Target", "clamped to the workspace box", error=False)
        self._send_target()

    def start_tracking(self, ack_timeout_s: float = 0.5) -> None:
        """Anchor the target at the vehicle's EE (no jump) and ask onboard to track it.

        Onboard refuses to track without a fresh target, and the target and the mode command
        travel on different Zenoh publishers (different priorities), so the mode may overtake
        the target: send the target first and wait (briefly) until onboard has accepted it.
        """
        seq = self._send_target()
        deadline = time.monotonic() + ack_timeout_s
        while seq > 0 and time.monotonic() < deadline:
            state = self.link.state.latest
            if isinstance(state, msg.VehicleState) and state.target_ack_seq >= seq:
                break
            time.sleep(0.005)
        self.link.send_mode("track")

    def _on_restart(self, event: viser.GuiEvent) -> None:
        panel = self.panels.get(event.client.client_id) if event.client is not None else None
        if panel is None or self._restart_vehicle is None:
            return
        try:
            self.lease.require_controller(panel.client.client_id, "restarting the twin")
        except LeaseError as e:
            self._notify(panel, "Refused", str(e))
            return
        if not link_lost(self._state()[1]):
            return  # it came back meanwhile
        what = self._restart_vehicle()
        self._log_line(what)
        self._notify(panel, "Vehicle", what, error=False)

    def _on_held(self, panel: ClientPanel, report: str) -> None:
        """The page's hold report: "held:<request>@t" or "miss:<request>:<seconds>@t"."""
        what, _, _stamp = report.partition("@")
        kind, _, rest = what.partition(":")
        request, _, seconds = rest.partition(":")
        if request not in HOLD:
            return  # not one of ours: no command
        if kind == "held":
            self._command(panel, request)  # type: ignore[arg-type]
        elif kind == "miss":
            self._notify(
                panel, request.capitalize(), f"hold the button for 1 s (released after {seconds} s)"
            )

    def _estop(self, why: str) -> None:
        """Anyone may stop the vehicle: no lease check, sent at once."""
        self.link.send_mode("estop")
        self.hand_back("e-stop")
        self._log_line(f"sent ESTOP ({why})")
        if self.recording is not None:
            self.recording.event("estop_sent", why)

    def command(self) -> EEPose | None:
        """The target being commanded now (the recorder's action: the shaped target that is
        sent), None while none is."""
        sent = self.arbiter.current()
        if self.lease.holder is None or sent is None:
            return None
        return sent

    def _on_pad(self, panel: ClientPanel) -> None:
        try:
            data = json.loads(panel.pad_field.value)
            axes = tuple(float(a) for a in data["axes"])
            buttons = tuple(bool(b) for b in data["buttons"])
            sent = float(data["t"]) / 1e3
        except (ValueError, KeyError, TypeError):
            return  # a malformed reading is no input: the target stays where it is
        if not math.isfinite(sent):
            return
        panel.pad = PadState(axes, buttons, panel.pad_clock.stamp(sent, time.monotonic()))
        if self.lease.is_controller(panel.client.client_id) and self._touched(panel.pad):
            self.hand_back("gamepad")  # at once, not on the UI loop's next tick
        if panel.pad_estop.pressed(self.jog.estop_pressed(panel.pad)):
            self._estop(f"gamepad of browser {panel.client.client_id}")
        if self.record is not None and panel.record is not None:
            self.record.on_pad(
                panel.record,
                panel.client.client_id,
                panel.pad,
                lambda t, b: self._notify(panel, t, b),
            )

    def _on_key(self, panel: ClientPanel, value: str) -> None:
        """A key without a button of its own (the recording hotkeys and Esc have theirs):
        operator input, so the controlling browser's takes the vehicle back."""
        key = value.rpartition("@")[0][:20]
        if key and self.lease.is_controller(panel.client.client_id):
            self.hand_back(f"key {key!r}")

    # --- target ----------------------------------------------------------------------------
    def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        g = self.gizmo
        if event.client_id is None or not self.lease.is_controller(event.client_id):
            return  # from a browser that just lost control (the gizmo left its view)
        # The gizmo was drawn at the autopilot's target (30 Hz): the drag goes on from there.
        self.hand_back("gizmo")
        self._observe()  # the newest mode, not the last tick's
        if not self.arbiter.request(g.position, quat_to_matrix(g.wxyz)):
            self._show_gizmo()  # not TRACKING: the target follows the EE, the gizmo goes back
            now = time.monotonic()
            panel = self.panels.get(event.client_id)
            if panel is not None and now - self._gizmo_hint_at > 5.0:  # once per drag
                self._gizmo_hint_at = now
                self._notify(
                    panel,
                    "Target",
                    "the target follows the vehicle until it tracks: press Track target first",
                    error=False,
                )
            return
        if self.arbiter.clamped:
            self._show_gizmo()  # where the target is: inside the workspace box
        # Send at once rather than on the sender's next 33 ms slot: the operator feels this.
        self.last_gizmo_seq = self._send_target()

    def _show_gizmo(self) -> None:
        pose = self.arbiter.requested()
        self.gizmo.show(pose.pos, matrix_to_quat(pose.R))

    def _observe(self) -> tuple[msg.VehicleState | None, float | None, bool]:
        """The newest state, its age and whether the link is lost, fed to the arbiter (every
        path that decides on a target reads the state through here)."""
        state, age = self._state()
        lost = link_lost(age)
        self.arbiter.on_state(state, not lost)
        return state, age, lost

    def _state(self) -> tuple[msg.VehicleState | None, float | None]:
        return self.link.state.latest, _age(self.link.state)  # type: ignore[return-value]

    # --- autopilot -------------------------------------------------------------------------
    def _touched(self, pad: PadState | None) -> bool:
        return pad_touched(pad, self.jog.cfg.deadzone)

    def engage_autopilot(self, client_id: int) -> None:
        """The controlling browser hands the vehicle to the autopilot, from the target it
        commands now; raises ``AutopilotError`` naming why not."""
        self.lease.require_controller(client_id, "the autopilot")
        panel = self.panels.get(client_id)
        now = time.monotonic()
        pads = (panel.pad if panel is not None else None, self._host_pad_reading())
        fresh = [p for p in pads if p is not None and now - p.stamp <= self.jog.cfg.stale_after]
        if any(self._touched(p) for p in fresh):
            raise AutopilotError("let go of the gamepad first (touching it takes control back)")
        current = self.arbiter.current()
        if current is None:
            raise AutopilotError("no commanded target yet")
        self.autopilot.engage(current)
        self._autopilot_events()

    def hand_back(self, cause: str) -> None:
        """Control back to the operator (no-op unless engaged): the jog target continues from
        the autopilot's last target, so nothing jumps."""
        self.arbiter.hand_back(self.autopilot.disengage(cause))
        self._autopilot_events()

    def _host_pad_reading(self) -> PadState | None:
        return self.host_pad.latest if self.host_pad is not None else None

    def _autopilot_events(self) -> None:
        """Engagements and hand-backs (the autopilot's own too) to the log and the take."""
        for event in self.autopilot.pop_events():
            self._log_line(f"autopilot {event}")
            if self.recording is not None:
                self.recording.event("autopilot", event)

    # --- loop ------------------------------------------------------------------------------
    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self._tick(now, now - last)
            except Exception as e:  # the UI must outlive a bad frame or a closed browser
                self._log_line(f"UI error: {e!r}")
            last = now
            self._stop.wait(max(0.0, self.period - (time.monotonic() - now)))

    def _send_loop(self) -> None:
        """Stream the target at the UI rate, on a fixed grid, while a browser holds control
        (through the link's relay process, which covers this thread's stalls: see
        ``targetrelay``)."""
        due = time.monotonic()
        while not self._stop.is_set():
            due = self.send_clock.next_due(due, time.monotonic())
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return
            try:
                self._send_target()
            except Exception as e:  # a closed session at shutdown; never kill the thread
                self._log_line(f"send error: {e!r}")

    def _send_target(self) -> int:
        """Send the arbiter's target if a browser holds control; returns its seq (-1: none)."""
        state, _, lost = self._observe()
        if self.limits_problem() is not None:
            if self.autopilot.engaged:
                self.hand_back("the vehicle's limits differ from this station's")
            self.link.stop_targets()
            return -1
        if self._other_station(state) is not None:
            # Another station flies the vehicle: its refusals of our stream would only bury
            # the operator in "no control" messages. Quiet until Take control.
            if self.autopilot.engaged:
                self.hand_back("another station has control of the vehicle")
            self.link.stop_targets()
            return -1
        if self.lease.holder is None or lost:
            if self.autopilot.engaged:
                self.hand_back("link lost" if lost else "no browser has control")
            # No browser in control: the stream stops now. No state seen here: perhaps only
            # this process was starved of the CPU, so the relay's keep-alive decides (it
            # repeats the last target for at most 1 s, then goes quiet by itself).
            if self.lease.holder is None:
                self.link.stop_targets()
            return -1
        now = time.monotonic()
        out = self.autopilot.target(now) if self.autopilot.engaged else None
        with self._send_lock:  # one sender at a time (the gizmo sends at once, from its callback)
            outgoing = self.arbiter.next(now, autopilot=out)
            if isinstance(outgoing, Idle):
                # A mode with nothing to stream: stop now. But not without a fresh state
                # (Idle.UNSURE): perhaps only this process was starved, and the relay's
                # keep-alive decides. Stopping the relay on that view left onboard without a
                # target for 0.3 s during drags: a HOLD.
                if outgoing is Idle.STOP:
                    self.link.stop_targets()
                return -1
            # Decided here, not read from ``autopilot.engaged`` later: a hand-back on another
            # thread between the autopilot's step and the send would mislabel this target.
            self.sending_from_autopilot = outgoing.from_autopilot
            pose = outgoing.pose
            return self.link.send_target(
                tuple(float(v) for v in pose.pos),
                tuple(float(v) for v in matrix_to_quat(pose.R)),
                pose.gripper,
            )

    def _tick(self, now: float, dt: float) -> None:
        if self.record is not None:
            self.record.poll()
        state, age, lost = self._observe()
        problem = self.limits_problem()
        self.banner.content = (
            f"### ⚠ LINK LOST: no vehicle state for {age:.1f} s"
            if lost and age is not None
            else "### ⚠ LINK LOST: no vehicle state yet"
            if lost
            else f"### ⚠ NOT COMMANDING: {problem}"
            if problem is not None
            else f"### ⚠ NOT IN CONTROL: {other} commands the vehicle; Take control takes it over"
            if (other := self._other_station(state)) is not None
            else ""
        )
        self.restart_button.visible = lost and self._restart_vehicle is not None
        with self.server.atomic():
            if state is not None and not lost:
                self.scene.show_state(state)
            tel = self.link.telemetry.latest
            if isinstance(tel, msg.Telemetry):
                self.scene.show_horizon(tel)
                self._record(now, tel)
            self._show_cameras(now)
        holder = self.lease.holder
        panel = self.panels.get(holder) if holder is not None else None
        host = self.host_pad.latest if self.host_pad is not None else None
        if self._host_estop.pressed(self.jog.estop_pressed(host)):
            self._estop(f"gamepad on the ground-station host ({self.host_pad.name})")
        pad, self.pad_source = choose_pad(
            panel.pad if panel is not None else None, host, now, self.jog.cfg
        )
        if self.autopilot.engaged and self._touched(pad):
            self.hand_back(f"gamepad ({self.pad_source})")
        self._autopilot_events()  # the autopilot's own hand-backs (mode change, policy error)
        moved = panel is not None and self.arbiter.step_jog(pad, now, dt)
        self.gizmo.attach(holder)  # the gizmo follows the lease, however it changed
        # The gizmo shows the requested target: the autopilot's, the EE's outside TRACKING,
        # the jog's. Never otherwise: while the operator drags it, a write from this thread
        # between viser storing a drag update and the gizmo callback reading it lost the drop.
        if moved or self.autopilot.engaged or self.arbiter.following or not self.arbiter.ready:
            self._show_gizmo()
        else:
            pose = self.arbiter.requested()  # as dragged: for the browsers that only watch
            self.gizmo.mark(pose.pos, matrix_to_quat(pose.R))
        sent = self.arbiter.current()
        if holder is not None and sent is not None and not lost:
            self.scene.show_commanded(sent.pos)
        self._show_status(state, age, tel)
        self.autopilot_panel.show()
        self._show_messages()
        for p in list(self.panels.values()):
            if p.notice.content and now - p.notice_at > NOTICE_S:
                p.notice.content = ""  # said; the messages list keeps what onboard reported
            ctrl = self.lease.is_controller(p.client.client_id)
            p.role.content = "**you have control**" if ctrl else "watch-only (e-stop works)"
            self._show_buttons(p, state, age, ctrl)
            p.readiness.content = readiness_line(state, age, ctrl)
            if self.record is not None and p.record is not None:
                self.record.show(p.record)

    def _show_buttons(self, p: ClientPanel, state, age, ctrl: bool) -> None:
        possible = possible_requests(
            state,
            age,
            is_controller=ctrl,
            safety=self.safety,
            gear_height=self.params.base.gear_height,
        )
        for request, button in p.buttons.items():
            disabled = request not in possible
            if button.disabled != disabled:  # a change only: each one is a websocket message
                button.disabled = disabled
        if p.take is not None:
            # Offered to a watching browser, and to the one in control while another ground
            # station holds the vehicle (it then takes the vehicle over).
            want = not ctrl or self._other_station(state) is not None
            if p.take.visible != want:
                p.take.visible = want

    def _show_cameras(self, now: float) -> None:
        """Each browser's camera line: what its feed showed (frames/s and their age)."""
        missing = [f"{name}: no frames" for name in CAMERAS if self.feeds.newest(name) is None]
        for p in list(self.panels.values()):
            gates = self.feeds.gates(p.client.client_id)
            if gates is None:
                p.camera_line.content = "cameras: no feed open (page connecting)"
                continue
            shown = []
            for name, gate in gates.items():
                lat = gate.latency_p50_ms()
                age = "" if lat is None else f", {lat:.0f} ms capture→shown"
                shown.append(f"{name} {gate.shown_rate_hz(now):.1f} fps shown{age}")
            p.camera_line.content = "cameras: " + " · ".join(shown + missing)

    def _record(self, now: float, tel: msg.Telemetry) -> None:
        if self.link.telemetry.count != self._telemetry_seen:
            self._telemetry_seen = self.link.telemetry.count
            samples = self.link.latency.samples
            self.history.add(now, tel, samples[-1] if samples else None)
        if now >= self._next_plot and len(self.history) >= 2:
            self._next_plot = now + 1.0 / PLOT_HZ
            for key, plot in self.plots.items():
                data = self.history.plot_data(key, now)
                if len(data[0]) >= 2:
                    plot.data = data

    def _show_status(self, state, age, tel) -> None:
        badge = "LINK LOST" if state is not None and link_lost(age) else None
        label = badge or ("no vehicle state" if state is None else f"{state.mode}")
        colour = "red" if badge else MODE_COLOUR.get(state.mode, "gray") if state else "gray"
        if self.mode_badge.label != label:
            self.mode_badge.label = label
            self.mode_badge.color = colour
        if state is None:
            self.status_line.content = "no vehicle state yet"
            self.details_line.content = ""
            return
        parts = self._status_parts(state, age, tel)
        primary = parts[:PRIMARY_PARTS]
        if isinstance(tel, msg.Telemetry) and tel.contact_held:
            primary.insert(2, HELD_AT_CONTACT)  # at a glance, beside the mode: re-aim the tool
        self.status_line.content = " · ".join(primary)
        self.details_line.content = " · ".join(parts[PRIMARY_PARTS:])

    def _status_parts(self, state, age, tel) -> list[str]:
        """The status bar: what an operator checks at a glance first, then link detail."""
        flying = state.mode in (Mode.HOVER, Mode.TRACKING, Mode.HOLD, Mode.LAND)
        holder = self.lease.holder
        parts = [
            f"**{state.mode}**",
            "armed"
            if state.mode is not Mode.DISARMED and state.mode is not Mode.ESTOP
            else "disarmed",
            "**LINK LOST**" if link_lost(age) else f"link {1e3 * (age or 0.0):.0f} ms",
            # The vehicle's control first: the banner says another station has it, and "control:
            # browser 1" beside it (this station's own lease) read as the opposite.
            f"control: {other} (not this station)"
            if (other := self._other_station(state)) is not None
            else f"control: browser {holder}"
            if holder is not None
            else "nobody has control",
            "EE ({:+.2f}, {:+.2f}, {:+.2f}) m".format(*state.ee_pos),
            f"altitude {state.base_pos[2]:.2f} m",
            battery_text(tel if isinstance(tel, msg.Telemetry) else None),
            f"state {self.link.state.rate_hz():.0f} Hz",
        ]
        lat = self.link.latency
        p50, jitter = lat.percentile(50), lat.jitter_ms()
        if p50 is not None and jitter is not None:
            parts.append(f"command→ack {p50:.0f} ms (jitter {jitter:.0f} ms)")
        if isinstance(tel, msg.Telemetry):
            tracking = state.mode in (Mode.TRACKING, Mode.HOLD)
            parts.append(f"EE error {100 * tel.ee_error_m:.1f} cm" if tracking else "EE error –")
            parts.append(f"{tel.controller} solve {tel.solve_ms:.1f} ms" if flying else "solve –")
            health = link_health(tel)
            if health is not None:
                parts.append(health)
        stream = self.stream_summary()
        if stream is not None:
            parts.append(stream)
        if self.arbiter.clamped:
            parts.append("**target clamped to the workspace box**")
        if self.pad_source == "host" and self.host_pad is not None:
            parts.append(f"gamepad: host ({self.host_pad.name})")
        elif self.pad_source == "browser":
            parts.append("gamepad: browser")
        return parts

    def stream_summary(self) -> str | None:
        """The target stream onboard receives, as one line (None until it has run)."""
        relay = self.link.relay
        fig = None if relay is None else stream_figures(relay.put_times())
        if fig is None:
            return None
        return (
            f"target stream {fig['rate_hz']:.0f} Hz (period p99 {fig['period_ms_p99']:.0f} ms, "
            f"max {fig['period_ms_max']:.0f} ms; {relay.repeats} repeats)"
        )

    def _show_messages(self) -> None:
        total, statuses = self.link.status_total, list(self.link.statuses)
        new = statuses[len(statuses) - min(total - self._status_seen, len(statuses)) :]
        keys = self.link.keys
        for st in new:
            if not st.accepted or st.code == msg.StatusCode.MODE_CHANGED:
                self._log_line(operator_message(st))
            notice = status_notice(st, keys.mode_cmd, keys.ee_target)
            if notice is not None:
                # Failsafes and landings to every browser; refusals to the one commanding.
                targets = (
                    list(self.panels.values())
                    if st.ref_key == ""
                    else [
                        p
                        for p in self.panels.values()
                        if self.lease.is_controller(p.client.client_id)
                    ]
                )
                for p in targets:
                    self._notify(p, notice.title, notice.body, error=notice.error)
        self._status_seen = total
        self.messages.content = "\n\n".join(self._log.lines(4))

    def _log_line(self, line: str) -> None:
        self._log.add(line, time.time())


def _camera_slot(name: str) -> str:
    """A camera's place in the Cameras folder: its caption and the element the page's camera
    worker draws into."""
    return (
        f'<div style="font-size:13px;padding:0 10px">{name} camera</div>'
        f'<div data-fh-camera="{name}" style="padding:0 10px 6px"></div>'
    )


def _feed_server(link: VehicleLink, host: str, port: int) -> CameraFeedServer:
    """The camera feeds on ``port``, or on a free port if that one is taken."""

    def newest(name: str) -> msg.CameraFrame | None:
        stream = link.cameras.get(name)
        frame = None if stream is None else stream.latest
        return frame if isinstance(frame, msg.CameraFrame) else None

    try:
        return CameraFeedServer(newest, CAMERAS, host=host, port=port)
    except OSError as e:
        feeds = CameraFeedServer(newest, CAMERAS, host=host, port=0)
        _log.warning("camera feeds: port %d is taken (%s), on %d instead", port, e, feeds.port)
        return feeds


def _add_plot(gui: viser.GuiApi, key: str) -> viser.GuiUplotHandle:
    spec = PLOTS[key]
    zeros = np.zeros(2)
    series = [{"label": "t (s)"}] + [
        {"label": f"{name} ({spec.unit})", "stroke": _COLOURS[i % len(_COLOURS)], "width": 1.5}
        for i, name in enumerate(spec.series)
    ]
    return gui.add_uplot(
        (np.array([-1.0, 0.0]), *(zeros for _ in spec.series)),
        tuple(series),  # type: ignore[arg-type]
        title=spec.title,
        scales={"x": {"time": False}},
        height=130,
    )


def _age(stream: Stream) -> float | None:
    return time.monotonic() - stream.arrivals[-1] if stream.arrivals else None
