"""Header models of rigfit.render/1 (frame 0 of every message; see protocol.py for who sends what).

Every header has `v` (must equal PROTOCOL) and `type` (the discriminator of `Message`). Unknown extra
fields are ignored, so a peer of the same version may add optional fields; a missing or wrong field is a
validation error. Binary payloads (images) never go in headers: they travel as raw frames after the
header and are described by ImageMeta, one per buffer, in order.
"""
from __future__ import annotations

import re
from typing import Annotated, Literal, Union

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter

from .pose import Pose
from .protocol import (CHUNK_SIZE, DISCONNECT, ERROR, HEARTBEAT, MAX_POSES, PROTOCOL, READY, REPLY, REQUEST,
                       RIG_ACK, RIG_CHUNK, RIG_FETCH, RIG_PUT, STATUS)

_SHA256 = re.compile(r"[0-9a-f]{64}")


def _sha256(value: str) -> str:
    if not _SHA256.fullmatch(value):
        raise ValueError(f"must be a sha256: 64 lower-case hex digits, got {value[:80]!r}")
    return value


Sha256 = Annotated[str, AfterValidator(_sha256)]  # lower-case hex sha256 (of a rig bundle)
Id = Annotated[str, Field(min_length=1)]


class _Header(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    v: Literal[PROTOCOL] = PROTOCOL


class RigRef(BaseModel):
    """Which rig to render: its bundle's sha256, and a registration folder to load it from if the worker
    does not hold it and can read that path (a shared disk); otherwise the worker fetches it from the broker."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    sha256: Sha256
    path: str | None = None  # a registration folder on a disk the workers share; None: must be held already


class ImageMeta(BaseModel):
    """Describes one raw image buffer: C-contiguous, shape (H, W, C), len(buffer) == H * W * C * itemsize."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    shape: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]
    dtype: Literal["uint8"] = "uint8"

    @property
    def nbytes(self) -> int:
        h, w, c = self.shape
        return h * w * c  # * itemsize (1 for uint8)


class Ready(_Header):
    """worker -> broker, once per (re)connect: who I am and which rigs I hold (warm)."""

    type: Literal[READY] = READY
    worker_id: Id
    rigs: list[Sha256] = Field(default_factory=list)  # bundles in the worker's cache
    current: Sha256 | None = None  # the rig loaded now (switching to it costs nothing)
    pid: Annotated[int, Field(ge=0)]


class Heartbeat(_Header):
    """Both ways: I am alive. worker_id is the sender's (the broker sends its own name). A worker about to
    block (loading a rig) sends grace_s: the broker then waits that long before presuming it dead."""

    type: Literal[HEARTBEAT] = HEARTBEAT
    worker_id: Id
    grace_s: Annotated[float, Field(ge=0, le=600)] | None = None


class RenderRequest(_Header):
    """broker -> worker: render these poses of this rig; answered by one REPLY or ERROR with request_id."""

    type: Literal[REQUEST] = REQUEST
    request_id: Id
    rig: RigRef
    poses: Annotated[list[Pose], Field(min_length=1, max_length=MAX_POSES)]


class RenderReply(_Header):
    """worker -> broker: images[i] (and buffer i) is the render of poses[i] of request request_id."""

    type: Literal[REPLY] = REPLY
    request_id: Id
    images: Annotated[list[ImageMeta], Field(min_length=1, max_length=MAX_POSES)]


class ErrorReply(_Header):
    """Either way: a request (or message) was refused. request_id is None if it could not be read."""

    type: Literal[ERROR] = ERROR
    request_id: Id | None = None
    code: Id  # one of protocol.ERROR_CODES
    message: str
    retry_after_s: float | None = None  # with BUSY: when to try again


class Disconnect(_Header):
    """Either way: the sender is going away / forgets the receiver; a worker that gets it reconnects."""

    type: Literal[DISCONNECT] = DISCONNECT
    reason: str = ""


Offset = Annotated[int, Field(ge=0)]
Size = Annotated[int, Field(ge=0, le=CHUNK_SIZE)]


class RigFetch(_Header):
    """worker -> broker: send me bytes [offset, offset + size) of bundle `rig`."""

    type: Literal[RIG_FETCH] = RIG_FETCH
    rig: Sha256
    offset: Offset = 0
    size: Annotated[int, Field(gt=0, le=CHUNK_SIZE)] = CHUNK_SIZE


class RigChunk(_Header):
    """broker -> worker: bytes [offset, offset + size) of bundle `rig` (total bytes) in one buffer."""

    type: Literal[RIG_CHUNK] = RIG_CHUNK
    rig: Sha256
    offset: Offset
    size: Size
    total: Offset


class RigPut(_Header):
    """client -> broker: bytes [offset, offset + size) of bundle `rig` (total bytes) in one buffer. A put
    with size 0 at offset 0 asks whether the broker already holds the bundle."""

    type: Literal[RIG_PUT] = RIG_PUT
    rig: Sha256
    offset: Offset
    size: Size
    total: Offset


class RigAck(_Header):
    """broker -> client: `received` bytes of `rig` are held; complete: the whole bundle is held and verified."""

    type: Literal[RIG_ACK] = RIG_ACK
    rig: Sha256
    received: Offset
    complete: bool


class Status(_Header):
    """client -> broker (no fields), broker -> client (filled in): the pool's state."""

    type: Literal[STATUS] = STATUS
    workers: int = 0
    idle: int = 0
    queued: int = 0
    inflight: int = 0
    rigs: list[Sha256] = Field(default_factory=list)
    busy_pids: list[int] = Field(default_factory=list)  # process ids of the workers rendering now


Header = Union[Ready, Heartbeat, RenderRequest, RenderReply, ErrorReply, Disconnect, RigFetch, RigChunk, RigPut,
               RigAck, Status]
Message = Annotated[Header, Field(discriminator="type")]
MESSAGE_ADAPTER: TypeAdapter[Header] = TypeAdapter(Message)
MODELS: dict[str, type[_Header]] = {m.model_fields["type"].default: m for m in Header.__args__}
