"""Header + buffers <-> ZeroMQ frames for rigfit.render/1. Never pickle: JSON header, raw buffers.

    encode(header, buffers) -> [header_json, *buffers]     (ready for socket.send_multipart(copy=False))
    decode(frames)          -> (header_model, [memoryview])  frames: bytes-likes or zmq.Frame

decode checks the protocol version before anything else and raises ProtocolVersionError when it differs,
then ProtocolError for any other malformed message. Both carry `.code` (the ERROR code to answer with)
and `.request_id` (when the header had a readable one), so a receiver can always reply ERROR.
This module does not import zmq: a zmq.Frame is read through its `.buffer` attribute.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np
from pydantic import BaseModel, ValidationError

from .messages import MODELS, Header, ImageMeta, RenderReply, RigChunk, RigPut
from .pose import validation_summary
from .protocol import BAD_REQUEST, MESSAGE_TYPES, PROTOCOL, VERSION_MISMATCH

BufferLike = bytes | bytearray | memoryview | np.ndarray


class ProtocolError(ValueError):
    """A message that does not follow rigfit.render/1. `code` is the ERROR code to reply with."""

    code = BAD_REQUEST

    def __init__(self, message: str, request_id: str | None = None):
        super().__init__(message)
        self.message = message
        self.request_id = request_id


class ProtocolVersionError(ProtocolError):
    """The peer speaks another protocol version (`peer_version`); nothing else in it was read."""

    code = VERSION_MISMATCH

    def __init__(self, peer_version: str, request_id: str | None = None):
        super().__init__(f"peer speaks {peer_version}, this side {PROTOCOL}: upgrade the older side", request_id)
        self.peer_version = peer_version


def _as_buffer(b: Any) -> memoryview:
    """A flat byte view of b without copying (copies only a non-contiguous array / view)."""
    if hasattr(b, "buffer") and not isinstance(b, memoryview):  # zmq.Frame
        b = b.buffer
    if isinstance(b, np.ndarray):
        b = np.ascontiguousarray(b)  # no copy when already C-contiguous
        return memoryview(b.reshape(-1).view(np.uint8))
    view = memoryview(b)
    if not view.c_contiguous:
        view = memoryview(view.tobytes())
    return view.cast("B") if (view.ndim != 1 or view.format != "B") else view


def _expected_sizes(header: BaseModel) -> list[tuple[int, str]]:
    """(bytes, what) for each buffer the header says follows it."""
    if isinstance(header, RenderReply):
        return [(m.nbytes, f"images[{i}] {list(m.shape)} {m.dtype}") for i, m in enumerate(header.images)]
    if isinstance(header, (RigChunk, RigPut)):
        return [(header.size, f"{header.type} size")]
    return []


def _check_buffers(header: BaseModel, buffers: Sequence[memoryview]) -> None:
    request_id = getattr(header, "request_id", None)
    expected = _expected_sizes(header)
    if len(buffers) != len(expected):
        raise ProtocolError(f"{header.type} header describes {len(expected)} buffer(s) but the message "
                            f"carries {len(buffers)}", request_id)
    for i, ((size, what), buf) in enumerate(zip(expected, buffers)):
        if buf.nbytes != size:
            raise ProtocolError(f"buffer {i} has {buf.nbytes} bytes but {what} needs {size}", request_id)


def encode(header: BaseModel, buffers: Sequence[BufferLike] = ()) -> list[bytes | memoryview]:
    """Frames for send_multipart: frame 0 = UTF-8 JSON header, then one raw frame per buffer.

    Buffers are not copied (numpy arrays are made C-contiguous first, which copies only if they were
    not). Raises ProtocolError if the buffers do not match the header's images (sender-side bug).
    """
    views = [_as_buffer(b) for b in buffers]
    _check_buffers(header, views)
    return [header.model_dump_json().encode("utf-8"), *views]


def decode(frames: Sequence[Any]) -> tuple[Header, list[memoryview]]:
    """Parse [header_json, *buffers] (bytes-likes or zmq.Frame) into (header model, buffer views).

    Raises ProtocolVersionError if `v` is not PROTOCOL (checked first), else ProtocolError for an empty
    message, a header that is not a UTF-8 JSON object, an unknown type, an invalid field, or buffers that
    do not match the header's images.
    """
    if not frames:
        raise ProtocolError("empty message: expected a JSON header frame")
    views = [_as_buffer(f) for f in frames]
    if views[0].nbytes == 0:
        raise ProtocolError("frame 0 is empty: expected a JSON header (rigfit.render/1 has no delimiter frame)")
    try:
        raw = json.loads(views[0].tobytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ProtocolError(f"header is not UTF-8 JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise ProtocolError(f"header must be a JSON object, got {type(raw).__name__}")
    request_id = raw.get("request_id") if isinstance(raw.get("request_id"), str) else None
    if "v" not in raw:
        raise ProtocolError(f"header has no protocol version 'v' (this side speaks {PROTOCOL})", request_id)
    if raw["v"] != PROTOCOL:
        raise ProtocolVersionError(str(raw["v"]), request_id)
    kind = raw.get("type")
    if kind not in MESSAGE_TYPES:
        raise ProtocolError(f"unknown message type {kind!r}: expected one of {', '.join(MESSAGE_TYPES)}",
                            request_id)
    try:
        header = MODELS[kind].model_validate(raw)
    except ValidationError as exc:
        raise ProtocolError(f"invalid {kind} header: {validation_summary(exc)}", request_id) from None
    buffers = views[1:]
    _check_buffers(header, buffers)
    return header, buffers


def peek(frames: Sequence[Any]) -> dict:
    """The raw header dict of [header_json, *buffers] after the version and type checks only.

    For relays (the broker) that route on a few fields and forward the frames unchanged: no model is
    built and no buffer is checked. Raises ProtocolVersionError / ProtocolError like decode().
    """
    if not frames:
        raise ProtocolError("empty message: expected a JSON header frame")
    first = frames[0]
    data = first.bytes if hasattr(first, "bytes") else bytes(first)
    try:
        raw = json.loads(data)
    except (UnicodeDecodeError, ValueError) as exc:
        raise ProtocolError(f"header is not UTF-8 JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise ProtocolError(f"header must be a JSON object, got {type(raw).__name__}")
    request_id = raw.get("request_id") if isinstance(raw.get("request_id"), str) else None
    if raw.get("v") != PROTOCOL:
        if "v" not in raw:
            raise ProtocolError(f"header has no protocol version 'v' (this side speaks {PROTOCOL})", request_id)
        raise ProtocolVersionError(str(raw["v"]), request_id)
    if raw.get("type") not in MESSAGE_TYPES:
        raise ProtocolError(f"unknown message type {raw.get('type')!r}: expected one of {', '.join(MESSAGE_TYPES)}",
                            request_id)
    return raw


def images_to_frames(images: Sequence[np.ndarray]) -> tuple[list[ImageMeta], list[memoryview]]:
    """(H, W, C) uint8 arrays -> (metas, zero-copy buffers) for a RenderReply. Raises ValueError otherwise."""
    metas, buffers = [], []
    for i, img in enumerate(images):
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.dtype != np.uint8:
            desc = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise ValueError(f"image {i} must be an (H, W, C) uint8 array, got {desc}")
        metas.append(ImageMeta(shape=img.shape, dtype="uint8"))
        buffers.append(_as_buffer(img))
    return metas, buffers


def frames_to_images(metas: Sequence[ImageMeta], buffers: Sequence[Any]) -> list[np.ndarray]:
    """Zero-copy (H, W, C) uint8 views of the buffers (read-only when the buffers are). Raises ProtocolError
    if the counts or sizes do not match."""
    if len(metas) != len(buffers):
        raise ProtocolError(f"{len(metas)} image(s) described but {len(buffers)} buffer(s) given")
    images = []
    for i, (meta, buf) in enumerate(zip(metas, buffers)):
        view = _as_buffer(buf)
        if view.nbytes != meta.nbytes:
            raise ProtocolError(f"buffer {i} has {view.nbytes} bytes but images[{i}] "
                                f"{list(meta.shape)} {meta.dtype} needs {meta.nbytes}")
        images.append(np.frombuffer(view, dtype=np.dtype(meta.dtype)).reshape(meta.shape))  # (H, W, C)
    return images
