"""Camera feeds to the browsers, beside the 3D scene's websocket.

Through viser's image widget a frame waited for the page's main thread twice: React's update,
then the ``<img>`` decode, both behind the software-rendered 3D view and the plots, so a
2-core machine showed 1-2 frames/s, 0.8-2 s old. Here each browser opens a websocket of its
own to this server (port: the UI's + 1, printed at start), read by a Web Worker in the page
that decodes each JPEG (``createImageBitmap``) and draws it into an ``OffscreenCanvas``: no
step of a frame runs on the page's main thread.

Flow control is the ``FrameGate``'s: per browser and camera, one frame in flight; the worker
answers each frame it drew with "camera:seq:latency_ms" (capture -> drawn, wall clock), and
whichever frame is newest then goes next. So a slow browser gets fewer, fresh frames, never a
queue. Frames go as the vehicle sent them, tagged (``frametag``) so the worker knows which
capture it drew.

Wire format (server -> browser): one binary message per frame, the tagged JPEG. Browser ->
server: text acknowledgements. Anything else from a browser is counted and ignored.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

from flyinghand.groundstation.framegate import FrameGate, parse_shown
from flyinghand.shared import messages as msg
from flyinghand.webui.frametag import FrameTagError, tag_jpeg
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response
from websockets.sync.server import Server, ServerConnection, serve

log = logging.getLogger(__name__)

PATH = "/cameras"
POLL_S = 0.004
"""How often a connection looks for a new frame (the cameras run at 30 Hz: at most 4 ms
added to a frame's age)."""
MAX_VIEWERS = 16
"""Browsers fed at once; more are refused (HTTP 503), so no page can make the station send
without bound."""
MAX_ACK_BYTES = 200


@dataclass
class Viewer:
    """One browser's feed: its gates (one per camera) and what it sent that made no sense."""

    client_id: int
    gates: dict[str, FrameGate]
    bad_acks: int = 0


FrameSource = Callable[[str], "msg.CameraFrame | None"]
"""The newest frame of a camera (None: none yet)."""


class CameraFeedServer:
    """Feeds every connected browser the newest frame of each camera, at its own pace."""

    def __init__(
        self,
        newest: FrameSource,
        cameras: tuple[str, ...],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
    ) -> None:
        self.newest = newest
        self.cameras = cameras
        self.viewers: dict[int, Viewer] = {}
        """client id -> its feed (the newest connection of a client wins)."""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._server: Server = serve(
            self._handle,
            host,
            port,
            process_request=self._check_request,
            compression=None,  # JPEGs do not compress; deflate would only cost CPU
            max_size=MAX_ACK_BYTES,
            logger=log,
        )
        self.port: int = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(
            target=self._server.serve_forever, name="camera-feeds", daemon=True
        )
        self._thread.start()

    def gates(self, client_id: int) -> Mapping[str, FrameGate] | None:
        """A browser's gates (None: it has no feed open)."""
        v = self.viewers.get(client_id)
        return None if v is None else v.gates

    def close(self) -> None:
        self._stop.set()
        self._server.shutdown()
        self._thread.join(timeout=5)

    # --- one browser -------------------------------------------------------------------
    def _check_request(self, conn: ServerConnection, request: Request) -> Response | None:
        path = urlsplit(request.path).path
        if path != PATH:
            return conn.respond(404, f"no feed at {path!r}: camera feeds are at {PATH}\n")
        if _client_id(request.path) is None:
            return conn.respond(400, "a camera feed needs ?client=<viser client id>\n")
        if len(self.viewers) >= MAX_VIEWERS:
            return conn.respond(503, f"{MAX_VIEWERS} browsers are watching the feeds already\n")
        return None

    def _handle(self, conn: ServerConnection) -> None:
        assert conn.request is not None
        client_id = _client_id(conn.request.path)
        assert client_id is not None  # _check_request refused the request otherwise
        viewer = Viewer(client_id, {name: FrameGate() for name in self.cameras})
        with self._lock:
            self.viewers[client_id] = viewer
        reader = threading.Thread(
            target=self._read_acks, args=(conn, viewer), name=f"camera-acks-{client_id}"
        )
        reader.start()
        try:
            self._send_frames(conn, viewer, reader)
        finally:
            with self._lock:
                if self.viewers.get(client_id) is viewer:
                    del self.viewers[client_id]
            conn.close()
            reader.join(timeout=5)

    def _send_frames(self, conn: ServerConnection, viewer: Viewer, reader: threading.Thread):
        tagged: dict[str, tuple[int, bytes]] = {}  # camera -> (seq, tagged bytes), reused
        while not self._stop.is_set() and reader.is_alive():
            now = time.monotonic()
            for name, gate in viewer.gates.items():
                frame = self.newest(name)
                if frame is None or not gate.offer(frame.seq, now):
                    continue
                cached = tagged.get(name)
                if cached is None or cached[0] != frame.seq:
                    cached = (frame.seq, _tagged(frame, name))
                    tagged[name] = cached
                try:
                    conn.send(cached[1])
                except ConnectionClosed:
                    return
            time.sleep(POLL_S)

    def _read_acks(self, conn: ServerConnection, viewer: Viewer) -> None:
        with contextlib.suppress(ConnectionClosed):
            for message in conn:  # ends when the browser goes
                try:
                    if not isinstance(message, str):
                        raise ValueError("a binary message")
                    camera, seq, latency_ms = parse_shown(message)
                    gate = viewer.gates[camera]
                except (ValueError, KeyError):
                    viewer.bad_acks += 1  # a confused page gets fewer frames, nothing worse
                    continue
                gate.on_shown(seq, latency_ms, time.monotonic())


def _client_id(path: str) -> int | None:
    """The viser client id a feed request names (None: none, or not a number)."""
    try:
        return int(parse_qs(urlsplit(path).query)["client"][0])
    except (KeyError, ValueError):
        return None


def _tagged(frame: msg.CameraFrame, name: str) -> bytes:
    """The frame's JPEG with its tag; a frame that is not a JPEG goes as it came (the worker
    cannot draw it, so the gate's timeout paces it)."""
    try:
        return tag_jpeg(frame.jpeg, name, frame.seq, frame.capture_unix_s)
    except FrameTagError:
        return frame.jpeg


WORKER_JS = r"""
// The page's camera worker: one socket to the feed server, one OffscreenCanvas per camera.
let ws = null, url = null, retry = null, records = [];
const canvases = {}, contexts = {}, newest = {};
const connect = () => {
  if (!url) return;
  const me = (ws = new WebSocket(url));
  me.binaryType = "arraybuffer";
  me.onmessage = async (e) => {
    const buf = e.data;
    if (!(buf instanceof ArrayBuffer) || buf.byteLength < 8) return;
    const head = new Uint8Array(buf, 0, Math.min(96, buf.byteLength));
    if (head[2] !== 0xff || head[3] !== 0xfe) return;  // untagged: not ours to answer
    const tag = new TextDecoder().decode(head.slice(6, 4 + ((head[4] << 8) | head[5])));
    const [fh, cam, seq, capture] = tag.split(":");
    const ctx = contexts[cam];
    if (fh !== "fh" || !ctx) return;  // no canvas yet: the server's timeout sends the next
    let bitmap;
    try {
      bitmap = await createImageBitmap(new Blob([buf], {type: "image/jpeg"}));
    } catch (err) {
      return;  // not a picture: unanswered, so the server paces this camera by its timeout
    }
    // Two decodes can be in flight (the server sends the next frame when an answer is late)
    // and finish out of order: never draw over a newer capture. By capture time, not seq: a
    // restarted vehicle counts from 0 again.
    if (+capture <= (newest[cam] ?? -Infinity)) {
      bitmap.close();  // unanswered: the newer frame's answer frees the camera's gate
      return;
    }
    newest[cam] = +capture;
    const c = canvases[cam];
    if (c.width !== bitmap.width || c.height !== bitmap.height) {
      c.width = bitmap.width;
      c.height = bitmap.height;
    }
    ctx.drawImage(bitmap, 0, 0);
    bitmap.close();
    const t = performance.timeOrigin + performance.now();
    const age = (t - 1000 * +capture).toFixed(1);
    if (me.readyState === WebSocket.OPEN) me.send(`${cam}:${seq}:${age}`);
    records.push([cam, +seq, 1000 * +capture, t]);
  };
  me.onclose = () => {
    if (ws !== me) return;
    ws = null;
    retry = setTimeout(connect, 1000);  // the station restarted or the network blinked
  };
};
setInterval(() => { if (records.length) { postMessage(records); records = []; } }, 200);
onmessage = (e) => {
  const d = e.data;
  if (d.canvas) {
    canvases[d.camera] = d.canvas;
    contexts[d.camera] = d.canvas.getContext("2d", {alpha: false});
  }
  if (d.url && d.url !== url) {
    url = d.url;
    clearTimeout(retry);
    if (ws) { const old = ws; ws = null; old.close(); }
    connect();
  }
};
"""
"""The page's camera worker (started by the station's page script)."""
