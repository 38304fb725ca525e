"""Zenoh session configuration.

Defaults are safe for one machine: peer mode, multicast scouting off, listening on 127.0.0.1
only, no authentication. Across machines the link is secured (``secure``): TLS endpoints with
certificates both ways from one authority (``certs.py``), and the listener enforcing an access
control list (``acl.py``); a peer whose certificate is missing, foreign or expired is refused.
"""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass
from typing import Literal

import zenoh
from flyinghand.shared.certs import Identity

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_SECURE_ENDPOINT = "tls/127.0.0.1:7447"


class TransportConfigError(ValueError):
    """An endpoint or mode that Zenoh would not accept."""


@dataclass(frozen=True)
class TransportConfig:
    mode: Literal["peer", "client", "router"] = "peer"
    """Zenoh session mode (``router``: ``flyinghand router``, a full router in this process)."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to."""
    multicast_scouting: bool = False
    """Off by default: discovery floods the LAN and finds strangers' sessions."""
    secure: Identity | None = None
    """mTLS with these files: every endpoint must be ``tls/``."""
    access_control: dict | None = None
    """The listener's access control (``acl.onboard_access_control``); needs ``secure``."""
    must_connect: bool = False
    """Fail to open unless the connect endpoints answer within ``connect_timeout_s``. Off by
    default: a station starts before its vehicle and picks it up when it comes (a refused
    certificate then looks like an absent vehicle, so stations check theirs first:
    ``certs.find_identity``)."""
    connect_timeout_s: float = 5.0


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
    if cfg.mode not in ("peer", "client", "router"):
        raise TransportConfigError(f"mode {cfg.mode!r} must be 'peer', 'client' or 'router'")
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
    if cfg.must_connect and cfg.connect:
        z.insert_json5("connect/timeout_ms", json.dumps(round(cfg.connect_timeout_s * 1000)))
        z.insert_json5("connect/exit_on_failure", "true")
    if cfg.secure is not None:
        _secure(z, cfg)
    elif cfg.access_control is not None:
        raise TransportConfigError("access control needs a secure (mTLS) transport")
    return z


def _secure(z: zenoh.Config, cfg: TransportConfig) -> None:
    ident = cfg.secure
    assert ident is not None
    plain = [e for e in (*cfg.listen, *cfg.connect) if not e.startswith("tls/")]
    if plain:
        raise TransportConfigError(
            f"a secure link takes tls/ endpoints only, not {', '.join(plain)} "
            "(e.g. tls/192.168.1.10:7447)"
        )
    for path in (ident.ca, ident.cert, ident.key):
        if not path.exists():
            raise TransportConfigError(f"{ident.role} identity: {path} does not exist")
    tls = {"root_ca_certificate": str(ident.ca), "enable_mtls": True}
    if cfg.listen:
        tls |= {"listen_certificate": str(ident.cert), "listen_private_key": str(ident.key)}
    if cfg.connect:
        tls |= {"connect_certificate": str(ident.cert), "connect_private_key": str(ident.key)}
    z.insert_json5("transport/link/tls", json.dumps(tls))
    # Gossip would introduce peers to each other past the listener's access control.
    z.insert_json5("scouting/gossip/enabled", "false")
    if cfg.access_control is not None:
        z.insert_json5("access_control", json.dumps(cfg.access_control))


def open_session(cfg: TransportConfig) -> zenoh.Session:
    """Open a session; the caller must close it (an unclosed session can hang at exit)."""
    try:
        return zenoh.open(zenoh_config(cfg))
    except zenoh.ZError as exc:
        raise TransportConfigError(f"could not open a Zenoh session with {cfg}: {exc}") from exc


def free_loopback_endpoint() -> str:
    """A Zenoh endpoint on a port that is free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"
