"""The ground side of the Zenoh link: send EE targets and mode commands, receive what the
vehicle publishes. Callbacks only store the newest decoded message (and count arrivals), so a
slow consumer never backs up the network thread.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import socket
import threading
import time
from bisect import bisect_right
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from flyinghand.groundstation.targetrelay import TargetRelay
from flyinghand.groundstation.telemetry import LatencyMonitor
from flyinghand.shared import messages as msg
from flyinghand.shared.certs import Role, find_identity
from flyinghand.shared.keys import Keys
from flyinghand.shared.transport import (
    DEFAULT_ENDPOINT,
    DEFAULT_SECURE_ENDPOINT,
    TransportConfig,
    TransportConfigError,
    open_session,
)


def add_link_args(p: argparse.ArgumentParser) -> None:
    """The options that say which vehicle to reach (``flyinghand ground``, ``flyinghand fly``)."""
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of the vehicle (repeatable; default {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--vehicle-id", default="uam0", help="vehicle id in the key expressions")
    p.add_argument(
        "--secure",
        type=Path,
        metavar="KEYS_DIR",
        default=None,
        help="mutual TLS with the ground certificate in KEYS_DIR (flyinghand keys); the "
        f"vehicle's endpoint is then tls/ (default {DEFAULT_SECURE_ENDPOINT})",
    )
    p.add_argument(
        "--identity",
        metavar="NAME",
        default=None,
        help="with --secure: which certificate of KEYS_DIR (ROLE-NAME.pem), where several",
    )


def link_transport(
    secure: Path | None,
    connect: list[str] | None,
    identity: str | None = None,
    *,
    role: Role = "ground",
) -> TransportConfig:
    """A ground-side link to the vehicle (a station's, or a monitor's with ``role``): plain to
    127.0.0.1 by default; with a keys folder, mTLS as ``role`` (``identity``: which of its
    certificates, where several)."""
    # A monitor is a Zenoh client: it may reach the vehicle through ``flyinghand router``, and
    # a peer with gossip off (as --secure sets it) got no data through a router (1.10.2).
    mode = "client" if role == "monitor" else "peer"
    if secure is None:
        if identity is not None:
            raise TransportConfigError("--identity needs --secure KEYS_DIR")
        return TransportConfig(mode=mode, connect=tuple(connect or [DEFAULT_ENDPOINT]))
    return TransportConfig(
        mode=mode,
        connect=tuple(connect or [DEFAULT_SECURE_ENDPOINT]),
        secure=find_identity(secure, role, identity),
    )


CONTROL_WAIT_S = 1.0
"""How long a command waits for the vehicle to answer this station's first control request."""
CONTROL_RETRY_S = 1.0

HISTORY_LEN = 512
"""Messages a stream keeps with their arrival times: 5 s of state at 100 Hz, 17 s of one
camera at 30 Hz — far longer than any stall a consumer (the recorder) must ride out."""


@dataclass
class Stream:
    """Newest message of one stream, arrival times (for rates) and a short timed history."""

    latest: object | None = None
    count: int = 0
    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=4096))
    errors: int = 0
    history: deque[tuple[float, object]] = field(default_factory=lambda: deque(maxlen=HISTORY_LEN))

    def add(self, m: object, t: float) -> None:
        self.history.append((t, m))
        self.latest = m
        self.count += 1
        self.arrivals.append(t)

    def at(self, t: float) -> object | None:
        """The newest message that had arrived by monotonic time ``t`` (None: none kept)."""
        hist = list(self.history)  # a snapshot: the network thread appends concurrently
        i = bisect_right(hist, t, key=lambda e: e[0])
        return hist[i - 1][1] if i else None

    def rate_hz(self, window_s: float = 2.0) -> float:
        now = time.monotonic()
        recent = [t for t in list(self.arrivals) if now - t <= window_s]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / (recent[-1] - recent[0])


class VehicleLink:
    def __init__(
        self,
        transport: TransportConfig,
        keys: Keys = Keys(),
        *,
        source: str = "ground",
        station: str | None = None,
    ) -> None:
        self.keys = keys
        self.source = source
        self.station = station or f"{source}@{socket.gethostname()}:{os.getpid()}"
        """This station's name in the control handshake (unique per process by default)."""
        self.lease = ""
        """The onboard control lease (``take_control``); every command carries it."""
        self.control_lost = ""
        """Why this station no longer has control (taken over); "" while it may take it. A
        station that lost control asks again only when told to (``take_control``)."""
        self.control_reply: msg.ControlReply | None = None
        self._control_asked = -math.inf
        self.transport = transport
        self._t0 = time.monotonic()
        self.session = open_session(transport)
        self._streaming = False
        self.relay: TargetRelay | None = None
        """Where targets go, once ``start_relay`` ran (else this session's publisher)."""
        self._lock = threading.Lock()
        self.state = Stream()
        self.telemetry = Stream()
        self.info = Stream()
        self.scene = Stream()
        """``SceneState``: object positions, from a vehicle flying a task's scene."""
        """The vehicle's ``VehicleInfo``: the limits and rates it runs with."""
        self.cameras: dict[str, Stream] = {}
        self.statuses: deque[msg.Status] = deque(maxlen=1024)
        self.status_total = 0
        """Statuses received since start (the deque keeps the newest 1024)."""
        self.latency = LatencyMonitor()
        """Command -> onboard acknowledgement, measured as each state arrives."""
        self._seq = 0
        self._target_pub = self.session.declare_publisher(
            keys.ee_target,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._mode_pub = self.session.declare_publisher(
            keys.mode_cmd, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._subs = [
            self.session.declare_subscriber(
                keys.state,
                self._on(
                    self.state, msg.VehicleState, lambda m: self.latency.on_state(m, self.now())
                ),
            ),
            self.session.declare_subscriber(
                keys.telemetry, self._on(self.telemetry, msg.Telemetry)
            ),
            self.session.declare_subscriber(keys.status, self._on_status),
            self.session.declare_subscriber(keys.cameras, self._on_camera),
            self.session.declare_subscriber(keys.info, self._on(self.info, msg.VehicleInfo)),
            self.session.declare_subscriber(keys.scene, self._on(self.scene, msg.SceneState)),
        ]
        self.query_info()

    def query_info(self) -> None:
        """Ask the vehicle what it runs with; the answer (if it is up) lands in ``info`` from
        Zenoh's thread, as the once-a-second publication does."""
        store = self._on(self.info, msg.VehicleInfo)

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                store(reply.ok)

        self.session.get(self.keys.info, on_reply, timeout=2.0)

    def _on(self, stream: Stream, kind: type, then: Callable[[object], object] | None = None):
        def cb(sample: zenoh.Sample) -> None:
            try:
                m = msg.decode(sample.payload.to_bytes(), kind)
            except msg.MessageError:
                stream.errors += 1
                return
            stream.add(m, time.monotonic())
            if then is not None:
                then(m)

        return cb

    def _on_status(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(msg.MessageError):
            st = msg.decode(sample.payload.to_bytes(), msg.Status)
            self._note_control(st)
            self.statuses.append(st)
            self.status_total += 1

    # --- command authority -----------------------------------------------------------------
    def _note_control(self, st: msg.Status) -> None:
        """What a status says of this station's lease (it may answer another's command: each
        conclusion holds whoever sent it)."""
        if not self.lease:
            return
        if st.code is msg.StatusCode.CONTROL and (
            f"from {self.station}" in st.reason or f"({self.station}'s lease" in st.reason
        ):
            # Taken over. The old lease stays on this station's commands: onboard knows it for
            # a former holder's and tells this station (not every sender at once) why.
            self.control_lost = st.reason
        elif st.code is msg.StatusCode.NO_CONTROL:
            if "no station has control" in st.reason:
                # The vehicle restarted (or the lease was released): take control afresh at
                # the next command, as at the first.
                self.lease = ""
            elif "control is held by " in st.reason and not self.control_lost:
                holder = st.reason.rsplit("control is held by ", 1)[1].split(")")[0]
                if holder != self.station:
                    self.control_lost = f"{holder} has control"

    def take_control(
        self, *, take_over: bool = False, timeout_s: float = CONTROL_WAIT_S
    ) -> msg.ControlReply | None:
        """Ask the vehicle for control (``take_over``: from the station holding it, who is
        told); the reply, or None when the vehicle did not answer within ``timeout_s``."""
        self._control_asked = time.monotonic()
        req = msg.ControlRequest(station=self.station, take_over=take_over)
        for r in self.session.get(self.keys.control, payload=msg.encode(req), timeout=timeout_s):
            if r.ok is None:
                continue
            try:
                reply = msg.decode(r.ok.payload.to_bytes(), msg.ControlReply)
            except msg.MessageError:
                continue
            if reply.granted:
                self.lease, self.control_lost = reply.lease, ""
            self.control_reply = reply
            return reply
        return None

    @property
    def has_control(self) -> bool:
        return bool(self.lease) and not self.control_lost

    def _command_lease(self) -> str:
        """The lease for a command about to go: taken (once a second at most) if this station
        has none and has not lost control to another."""
        if (
            not self.lease
            and not self.control_lost
            and time.monotonic() - self._control_asked > CONTROL_RETRY_S
        ):
            self.take_control()
        return self.lease

    def _on_camera(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            stream = self.cameras.setdefault(name, Stream())
        self._on(stream, msg.CameraFrame)(sample)

    def now(self) -> float:
        return time.monotonic() - self._t0

    def send_target(
        self,
        ee_pos: tuple[float, float, float],
        ee_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
        gripper: float = 0.0,
    ) -> int:
        self._seq += 1
        stamp = self.now()
        self.latency.sent(self._seq, stamp)
        payload = msg.encode(
            msg.EETarget(
                seq=self._seq,
                stamp=stamp,
                ee_pos=ee_pos,
                ee_quat=ee_quat,
                gripper=gripper,
                source=self.source,
                lease=self._command_lease(),
            )
        )
        if self.relay is not None:
            self.relay.send(payload)
            self._streaming = True
        else:
            self._target_pub.put(payload)
        return self._seq

    def stop_targets(self) -> None:
        """Nothing to stream for now (the relay stops repeating the last target)."""
        if self.relay is not None and self._streaming:
            self.relay.stop()
            self._streaming = False

    def start_relay(self, period_s: float) -> TargetRelay:
        """Send targets through a process of their own from now on (see ``targetrelay``)."""
        if self.relay is None:
            self.relay = TargetRelay(self.transport, self.keys.ee_target, period_s)
        return self.relay

    def send_mode(self, request: msg.ModeRequest) -> int:
        self._seq += 1
        self._mode_pub.put(
            msg.encode(
                msg.ModeCommand(
                    seq=self._seq,
                    stamp=self.now(),
                    request=request,
                    source=self.source,
                    lease="" if request == "estop" else self._command_lease(),
                )
            )
        )
        return self._seq

    def send_raw(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def wait_status(self, predicate, timeout: float = 5.0) -> msg.Status | None:
        """First status (already received or arriving within ``timeout``) matching predicate."""
        deadline = time.monotonic() + timeout
        while True:
            for st in list(self.statuses):
                if predicate(st):
                    return st
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.01)

    def close(self) -> None:
        if self.relay is not None:
            self.relay.close()
            self.relay = None
        for s in self._subs:
            s.undeclare()
        self._target_pub.undeclare()
        self._mode_pub.undeclare()
        self.session.close()

    def __enter__(self) -> VehicleLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
