"""A message socket pair between two processes of one machine.

SOCK_SEQPACKET, one datagram per message: a reader sees a message only when all of it is there.
(A multiprocessing pipe writes a message over 16 kB as a header and then a body; a writer
preempted between the two left the onboard 100 Hz loop blocked in ``recv`` for tens of ms.)
"""

from __future__ import annotations

import pickle
import select
import socket

MAX_MESSAGE_BYTES = 4 << 20
"""Largest message either way (a 640x480 JPEG is 10-100 kB): the sockets' buffers are sized
for it, so a datagram always fits whole."""


class Channel:
    """One end of a message socket pair: each message arrives whole or not at all."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    @staticmethod
    def pair() -> tuple[Channel, Channel]:
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        for s in (a, b):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, MAX_MESSAGE_BYTES)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, MAX_MESSAGE_BYTES)
        return Channel(a), Channel(b)

    def send(self, obj: object) -> None:
        self.sock.sendall(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))

    def poll(self, timeout: float = 0.0) -> bool:
        return bool(select.select([self.sock], [], [], timeout)[0])

    def recv(self) -> object:
        """The next message (blocks until one is there); EOFError once the peer is gone."""
        data = self.sock.recv(MAX_MESSAGE_BYTES)
        if not data:
            raise EOFError("the other end closed")
        return pickle.loads(data)

    def close(self) -> None:
        self.sock.close()
