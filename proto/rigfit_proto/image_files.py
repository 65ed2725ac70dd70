"""Image files through Pillow: header sizes without decoding, EXIF orientation, animated GIF frames.

One header check for every way frames come in (`rigfit fit` and the gateway's uploads): `image_size(path)`
reads only the header, so a decompression bomb (a small file declaring a huge image) is refused before any
decoder allocates its pixels. Pillow's own bomb guard (`Image.MAX_IMAGE_PIXELS`) is left as it is: a header
past it raises ImageTooLarge without a size.

- `image_size(path) -> (w, h) | None`: None when Pillow does not know the format (the decoder names it).
- `orientation(path) -> int`: the EXIF orientation tag (1 = as stored; 2..8 = flipped/rotated).
- `decode_oriented(path) -> ndarray`: the image as a viewer shows it (exif_transpose), RGB or RGBA uint8.
- `gif_frames(path)`: every frame of a (possibly animated) GIF, composited as Pillow plays it, RGBA uint8.
- `gif_fps(path)`: frames per second from the frames' own durations (their mean); a duration of 0 or under
  MIN_GIF_DELAY_MS plays at DEFAULT_GIF_DELAY_MS, as web browsers do.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, ImageSequence, UnidentifiedImageError

MIN_GIF_DELAY_MS = 20
DEFAULT_GIF_DELAY_MS = 100
_ORIENTATION_TAG = 0x0112
_UNREADABLE = (UnidentifiedImageError, OSError, ValueError, SyntaxError, EOFError)


class ImageTooLarge(ValueError):
    """The header declares more pixels than Pillow's decompression-bomb limit; str() says so."""


def _open(path: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own limits are lower
        try:
            return Image.open(path)
        except Image.DecompressionBombError:
            raise ImageTooLarge(f"more than {2 * (Image.MAX_IMAGE_PIXELS or 0)} pixels "
                                "(a decompression bomb?)") from None


def image_size(path: str | Path) -> tuple[int, int] | None:
    """(width, height) from the header, nothing decoded; None if Pillow cannot identify the file."""
    try:
        with _open(Path(path)) as im:
            return im.size
    except ImageTooLarge:
        raise
    except _UNREADABLE:
        return None


def orientation(path: str | Path) -> int:
    """The EXIF orientation (1..8) of the image at `path`; 1 when it has none or cannot be read."""
    try:
        with _open(Path(path)) as im:
            value = im.getexif().get(_ORIENTATION_TAG, 1)
    except _UNREADABLE:
        return 1
    return value if isinstance(value, int) and 1 <= value <= 8 else 1


def decode_oriented(path: str | Path) -> np.ndarray:
    """The image turned as its EXIF orientation says, (H, W, 3|4) uint8. Raises ValueError if unreadable."""
    try:
        with _open(Path(path)) as im:
            im = ImageOps.exif_transpose(im)
            mode = "RGBA" if "A" in im.getbands() or "transparency" in im.info else "RGB"
            return np.asarray(im.convert(mode))
    except ImageTooLarge:
        raise
    except _UNREADABLE as e:
        raise ValueError(f"not a readable image ({type(e).__name__})") from None


def gif_frames(path: str | Path) -> Iterator[np.ndarray]:
    """Every frame of the GIF at `path` in order, (H, W, 4) uint8 RGBA. Raises ValueError if unreadable."""
    try:
        with _open(Path(path)) as im:
            for frame in ImageSequence.Iterator(im):
                yield np.asarray(frame.convert("RGBA"))
    except ImageTooLarge:
        raise
    except _UNREADABLE as e:
        raise ValueError(f"decoding stopped ({type(e).__name__})") from None


def gif_fps(path: str | Path) -> float | None:
    """Frames per second of the GIF at `path` from its frame durations; None if it cannot be read."""
    delays = []
    try:
        with _open(Path(path)) as im:
            for frame in ImageSequence.Iterator(im):
                ms = frame.info.get("duration") or 0
                delays.append(ms if ms >= MIN_GIF_DELAY_MS else DEFAULT_GIF_DELAY_MS)
    except _UNREADABLE:
        pass
    return 1000.0 / (sum(delays) / len(delays)) if delays else None
