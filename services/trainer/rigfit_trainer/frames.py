"""Target frames in: moved to rigfit_proto.frames (torch-free, shared with the gateway). Re-exported here."""

from rigfit_proto.frames import (ASPECT_TOL, IMAGE_EXT, MAX_SIDE, MIN_SIDE, SEQUENCE_EXT, VIDEO_EXT, FrameError,
                                 FramesError, conform, expand, natural_key, read_frames, size_problem)

__all__ = ["ASPECT_TOL", "IMAGE_EXT", "MAX_SIDE", "MIN_SIDE", "SEQUENCE_EXT", "VIDEO_EXT", "FrameError",
           "FramesError", "conform", "expand", "natural_key", "read_frames", "size_problem"]
