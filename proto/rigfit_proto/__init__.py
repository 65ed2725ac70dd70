"""rigfit's wire contract: the render protocol's constants, messages and framing.

Nothing here imports bpy or torch: every service (and outside tools) can depend on it.
"""

from .framing import (ProtocolError, ProtocolVersionError, decode, encode, frames_to_images,
                      images_to_frames)
from .messages import (Disconnect, ErrorReply, Heartbeat, ImageMeta, Message, Ready, RenderReply,
                       RenderRequest, RigRef)
from .pose import BoneChannels, Pose, validation_summary
from .protocol import PROTOCOL

__all__ = [
    "PROTOCOL",
    "BoneChannels", "Pose", "validation_summary",
    "Disconnect", "ErrorReply", "Heartbeat", "ImageMeta", "Message", "Ready", "RenderReply",
    "RenderRequest", "RigRef",
    "ProtocolError", "ProtocolVersionError", "decode", "encode", "frames_to_images", "images_to_frames",
]
