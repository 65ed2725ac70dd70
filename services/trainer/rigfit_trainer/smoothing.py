"""Temporal smoothing of a finished sequence: moved to rigfit_proto.smoothing (pure numpy, shared with the
gateway's export). Re-exported here."""

from rigfit_proto.smoothing import (BETA, BONE_CHANNELS, D_CUTOFF_HZ, DEAD_ZONE, MIN_CUTOFF_HZ, min_cutoff,
                                    smooth_frames)

__all__ = ["BETA", "BONE_CHANNELS", "D_CUTOFF_HZ", "DEAD_ZONE", "MIN_CUTOFF_HZ", "min_cutoff", "smooth_frames"]
