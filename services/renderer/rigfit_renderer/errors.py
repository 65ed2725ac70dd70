"""The renderer's exceptions. Pure Python: importing this never imports bpy."""
from __future__ import annotations

from rigfit_proto.errors import RigfitError


class RigfitRendererError(RigfitError):
    """Base of every error the renderer raises on purpose (anything else is a bug)."""


class RenderError(RigfitRendererError):
    """A render request that cannot be served; the worker replies ERROR with `code` and `message`.

    `code` is one of rigfit_proto.protocol.ERROR_CODES (e.g. UNKNOWN_BONE, BAD_VALUE, RIG_NOT_FOUND);
    `message` says what to fix, for a human ("pose 2 names bone 'Chinn', which the rig does not have").
    """

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class RigImportError(RigfitRendererError):
    """A rig file could not be imported (unsupported format, broken file, no armature, ...)."""


class RegistrationError(RigfitRendererError):
    """A rig imported but could not be registered (no head bone, no facial controls, ...)."""
