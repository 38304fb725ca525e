"""Zenoh session configuration.

Defaults are safe for a lab network: peer mode, multicast scouting off, listening on
127.0.0.1 only. Other machines join with explicit endpoints (``--listen``/``--connect``) or
through a zenohd router in client mode.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Literal

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class TransportConfigError(ValueError):
    """An endpoint or mode that Zenoh would not accept."""


@dataclass(frozen=True)
class TransportConfig:
    mode: Literal["peer", "client"] = "peer"
    """Zenoh session mode."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to."""
    multicast_scouting: bool = False
    """Off by default: discovery floods the LAN and finds strangers' sessions."""


def _check_endpoint(endpoint: str) -> str:
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not rest:
        raise TransportConfigError(
            f"endpoint {endpoint!r} is not of the form tcp/HOST:PORT (or udp/, tls/, quic/)"
        )
    return endpoint


REAL_TIME_QUEUE_BATCHES = 8
"""Batches the real-time priority queue holds (Zenoh allows 1-16): 40 ms of state and
telemetry."""


def zenoh_config(cfg: TransportConfig) -> zenoh.Config:
    if cfg.mode not in ("peer", "client"):
        raise TransportConfigError(f"mode {cfg.mode!r} must be 'peer' or 'client'")
    if cfg.mode == "client" and not cfg.connect:
        raise TransportConfigError("client mode needs at least one connect endpoint")
    z = zenoh.Config()
    z.insert_json5("mode", json.dumps(cfg.mode))
    z.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    z.insert_json5("listen/endpoints", json.dumps([_check_endpoint(e) for e in cfg.listen]))
    z.insert_json5("connect/endpoints", json.dumps([_check_endpoint(e) for e in cfg.connect]))
    # Zenoh's default is 2 batches per priority queue. State and telemetry are put express
    # (a batch each) back to back every tick; with 2, a send thread a millisecond late on a
    # busy machine made the next put wait, then drop (3 % of states lost on 127.0.0.1).
    z.insert_json5("transport/link/tx/queue/size/real_time", json.dumps(REAL_TIME_QUEUE_BATCHES))
    return z


def open_session(cfg: TransportConfig) -> zenoh.Session:
    """Open a session; the caller must close it (an unclosed session can hang at exit)."""
    try:
        return zenoh.open(zenoh_config(cfg))
    except zenoh.ZError as exc:
        raise TransportConfigError(f"could not open a Zenoh session with {cfg}: {exc}") from exc
