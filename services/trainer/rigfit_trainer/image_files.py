"""Image files through Pillow: moved to rigfit_proto.image_files (shared with the gateway). Re-exported here."""

from rigfit_proto.image_files import (DEFAULT_GIF_DELAY_MS, MIN_GIF_DELAY_MS, ImageTooLarge, decode_oriented,
                                      gif_fps, gif_frames, image_size, orientation)

__all__ = ["DEFAULT_GIF_DELAY_MS", "MIN_GIF_DELAY_MS", "ImageTooLarge", "decode_oriented", "gif_fps", "gif_frames",
           "image_size", "orientation"]
