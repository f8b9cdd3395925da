"""Framed messages over a byte stream (see crates/sim-bridge/PROTOCOL.md).

frame   = u32 LE body_len, body
body    = u32 LE header_len, header (UTF-8 JSON object with an "op" field), payload (raw bytes)
"""

from __future__ import annotations

import json
import struct

MAX_FRAME = 64 << 20


class FrameError(Exception):
    """The stream cannot be read as frames any more."""


def _read_exact(stream, n: int) -> bytes | None:
    data = stream.read(n)
    if not data:
        return None
    while len(data) < n:
        more = stream.read(n - len(data))
        if not more:
            raise FrameError(f"stream ended inside a frame ({len(data)} of {n} bytes)")
        data += more
    return data


def read_frame(stream):
    """Returns (header dict, payload bytes), or None at a clean end of stream."""
    raw = _read_exact(stream, 4)
    if raw is None:
        return None
    (body_len,) = struct.unpack("<I", raw)
    if body_len < 4 or body_len > MAX_FRAME:
        raise FrameError(f"frame length {body_len} outside [4, {MAX_FRAME}]")
    body = _read_exact(stream, body_len)
    if body is None:
        raise FrameError("stream ended after a frame length")
    (header_len,) = struct.unpack_from("<I", body)
    if header_len > body_len - 4:
        raise FrameError(f"header length {header_len} exceeds the frame")
    try:
        header = json.loads(body[4 : 4 + header_len])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        # The frame itself was well delimited, so the stream is still usable.
        return {"op": None, "_error": f"header is not JSON: {e}"}, b""
    if not isinstance(header, dict):
        return {"op": None, "_error": "header is not a JSON object"}, b""
    return header, body[4 + header_len :]


def write_frame(stream, header: dict, payload: bytes = b"") -> None:
    h = json.dumps(header, separators=(",", ":")).encode()
    stream.write(struct.pack("<II", 4 + len(h) + len(payload), len(h)) + h + payload)
    stream.flush()
