"""Label a camera JPEG with where and when it was captured, without re-encoding it.

The label is a JPEG comment segment (COM, 0xFFFE) right after the start-of-image marker:
decoders skip it, so the picture is unchanged, but any consumer holding the bytes — the
latency benchmark's script in the browser, a saved frame — can tell which capture it is.
Cost: one copy of the bytes (~10 us for a 640x480 frame).
"""

from __future__ import annotations

import struct

SOI = b"\xff\xd8"
COM = b"\xff\xfe"
PREFIX = "fh"


class FrameTagError(ValueError):
    """The bytes are not a JPEG, or carry no flyinghand tag."""


def tag_jpeg(jpeg: bytes, camera: str, seq: int, capture_unix_s: float) -> bytes:
    if not jpeg.startswith(SOI):
        raise FrameTagError(f"camera {camera!r} frame {seq} is not a JPEG (no SOI marker)")
    text = f"{PREFIX}:{camera}:{seq}:{capture_unix_s:.6f}".encode()
    # The segment length counts its own two bytes but not the marker.
    return SOI + COM + struct.pack(">H", len(text) + 2) + text + jpeg[2:]


def read_tag(jpeg: bytes) -> tuple[str, int, float]:
    """(camera, seq, capture_unix_s) of a tagged frame."""
    if not (jpeg.startswith(SOI) and jpeg[2:4] == COM):
        raise FrameTagError("no comment segment after the JPEG start marker")
    (length,) = struct.unpack(">H", jpeg[4:6])
    parts = jpeg[6 : 4 + length].decode(errors="replace").split(":")
    if len(parts) != 4 or parts[0] != PREFIX:
        raise FrameTagError(f"comment {':'.join(parts)!r} is not a flyinghand frame tag")
    return parts[1], int(parts[2]), float(parts[3])
