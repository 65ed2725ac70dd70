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
from .protocol import DISCONNECT, ERROR, HEARTBEAT, MAX_POSES, PROTOCOL, READY, REPLY, REQUEST

_SHA256 = re.compile(r"[0-9a-f]{64}")


def _sha256(value: str) -> str:
    if not _SHA256.fullmatch(value):
        raise ValueError(f"must be a sha256: 64 lower-case hex digits, got {value[:80]!r}")
    return value


Sha256 = Annotated[str, AfterValidator(_sha256)]  # lower-case hex sha256 of a rig file
Id = Annotated[str, Field(min_length=1)]


class _Header(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    v: Literal[PROTOCOL] = PROTOCOL


class RigRef(BaseModel):
    """Which rig to render: its sha256, and where to load it from if the worker does not hold it."""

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
    rigs: list[Sha256] = Field(default_factory=list)
    pid: Annotated[int, Field(ge=0)]


class Heartbeat(_Header):
    """Both ways, when idle: I am alive. worker_id is the sender's (the broker sends its own name)."""

    type: Literal[HEARTBEAT] = HEARTBEAT
    worker_id: Id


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


class Disconnect(_Header):
    """Either way: the sender is going away / forgets the receiver; a worker that gets it reconnects."""

    type: Literal[DISCONNECT] = DISCONNECT
    reason: str = ""


Header = Union[Ready, Heartbeat, RenderRequest, RenderReply, ErrorReply, Disconnect]
Message = Annotated[Header, Field(discriminator="type")]
MESSAGE_ADAPTER: TypeAdapter[Header] = TypeAdapter(Message)
MODELS: dict[str, type[_Header]] = {m.model_fields["type"].default: m for m in Header.__args__}
