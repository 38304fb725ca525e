"""A bench's helper process, asked over a socket pair: one JSON line per request, one per answer.

The fault wire (``wire.py``: a relay that must not share the bench's GIL) and the acados
reference (``acados_ref.py``: another casadi on its path) run this way. The child gets its end
of the pair as ``argv[1]``; closing ours is the request to stop (the child reads end-of-file).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from collections.abc import Mapping, Sequence
from typing import Any, TextIO


class ChildGone(RuntimeError):
    """The helper process exited, or its socket broke, before it answered."""


class ChildProcess:
    def __init__(
        self,
        module: str,
        args: Sequence[str] = (),
        *,
        what: str,
        pass_fds: Sequence[int] = (),
        env: Mapping[str, str] | None = None,
    ) -> None:
        """``python -m module <its socket fd> *args`` with ``pass_fds`` open in it too;
        ``what`` names it in errors."""
        self.what = what
        self._sock, theirs = socket.socketpair()
        self._replies = self._sock.makefile("r")
        cmd = [sys.executable, "-m", module, str(theirs.fileno()), *args]
        fds = (theirs.fileno(), *pass_fds)
        self.proc = subprocess.Popen(cmd, pass_fds=fds, env=None if env is None else dict(env))
        theirs.close()

    def read(self) -> Any:
        """The child's next line (its answer, or a greeting it sends unasked)."""
        try:
            line = self._replies.readline()
        except OSError as e:
            raise ChildGone(f"{self.what} is gone: {e}") from e
        if not line:
            code = self.proc.wait(timeout=30)
            raise ChildGone(f"{self.what} exited ({code}); its output is above")
        return json.loads(line)

    def call(self, request: Mapping[str, Any]) -> Any:
        """Send one request, return its answer (an answer ``{"error": ...}`` raises)."""
        try:
            self._sock.sendall(json.dumps(request).encode() + b"\n")
        except OSError as e:
            raise ChildGone(f"{self.what} is gone: {e}") from e
        reply = self.read()
        if isinstance(reply, dict) and "error" in reply:
            raise ChildGone(f"{self.what}: {reply['error']}")
        return reply

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop it: our end closed is its end-of-file; killed if it does not exit in time."""
        self._replies.close()
        self._sock.close()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=timeout_s)


def serve_socket(fd: int) -> tuple[socket.socket, TextIO]:
    """The child's end: the socket whose fd the parent passed, and a reader of its lines."""
    sock = socket.socket(fileno=fd)
    return sock, sock.makefile("r")


def answer(sock: socket.socket, reply: Any) -> None:
    """Send one answer line from the child."""
    sock.sendall(json.dumps(reply).encode() + b"\n")
