"""Target frames in: image files, folders of images (natural sort), one video (PyAV) or one GIF (Pillow).

Contract (docs/contract.md, command line): frames of the registration's aspect ratio are resampled to its
resolution; RGBA is composited on the registration's background; grayscale is expanded; any other aspect
ratio is an error. Each frame comes out as (source label, (H, W, 3) uint8 RGB) or as a FrameError for that
frame alone, so one bad frame does not lose the others. Every image's header size is checked before it is
decoded (image_files.image_size: a decompression bomb never reaches a decoder); a photo's EXIF orientation
is applied (the frame as viewers show it). A GIF is a sequence like a video: every frame (`name.gif#n`), its
fps from the frames' durations (image_files.gif_fps).

Torch-free, shared by `rigfit fit` (rigfit_trainer.cli_fit) and the gateway's uploads (rigfit_api.uploads). The
accepted file types and side limits are the job contract's (rigfit_proto.job). Decoding needs the `frames`
extra of rigfit-proto (Pillow, OpenCV, PyAV); cv2 and av are imported when a frame is decoded.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import image_files
from .errors import RigfitError
from .job import IMAGE_EXT, MAX_SIDE, MIN_SIDE, SEQUENCE_EXT, VIDEO_EXT

__all__ = ["ASPECT_TOL", "IMAGE_EXT", "MAX_SIDE", "MIN_SIDE", "SEQUENCE_EXT", "VIDEO_EXT", "FrameError",
           "FramesError", "conform", "expand", "natural_key", "read_frames", "size_problem"]

ASPECT_TOL = 0.01


class FramesError(RigfitError):
    """The frame list itself is unusable (no frames, unknown file type, an unreadable video)."""


@dataclass
class FrameError:
    source: str
    message: str


def natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def expand(paths: list[str]) -> tuple[list[Path], Path | None]:
    """(image files in order, or the one video). Raises FramesError for empty folders, unknown types, mixes."""
    images: list[Path] = []
    video = None
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = sorted((q for q in p.iterdir() if q.suffix.lower() in IMAGE_EXT), key=lambda q: natural_key(q.name))
            if not found:
                raise FramesError(f"folder {p} holds no images ({', '.join(sorted(IMAGE_EXT))})")
            images += found
        elif not p.exists():
            raise FramesError(f"{p} does not exist")
        elif p.suffix.lower() in VIDEO_EXT | SEQUENCE_EXT:
            if video is not None or len(paths) > 1:
                raise FramesError("give one video, or image files/folders, not both")
            video = p
        elif p.suffix.lower() in IMAGE_EXT:
            images.append(p)
        else:
            raise FramesError(f"{p.name}: unknown frame type {p.suffix or '(none)'}: give images, one video or one GIF")
    if not images and video is None:
        raise FramesError("no frames given")
    return images, video


def conform(img: np.ndarray, resolution: tuple[int, int], background: tuple[float, float, float]) -> np.ndarray:
    """Any decoded image -> (H, W, 3) uint8 RGB at `resolution` (W, H). Raises ValueError with what is wrong."""
    import cv2

    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"unsupported pixel format {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    if min(h, w) < MIN_SIDE or max(h, w) > MAX_SIDE:
        raise ValueError(f"{w}x{h} pixels: frames must be {MIN_SIDE} to {MAX_SIDE} pixels a side")
    want_w, want_h = resolution
    if abs(w / h - want_w / want_h) > ASPECT_TOL * want_w / want_h:
        raise ValueError(f"aspect ratio {w}x{h} does not match the registration's {want_w}x{want_h}: crop the frames")
    if img.shape[2] == 4:
        alpha = img[:, :, 3:4].astype(np.float32) / 255.0
        bg = np.array(background, np.float32) * 255.0
        img = (img[:, :, :3].astype(np.float32) * alpha + bg * (1 - alpha) + 0.5).astype(np.uint8)
    if (w, h) != (want_w, want_h):
        interp = cv2.INTER_AREA if w > want_w else cv2.INTER_LINEAR
        img = cv2.resize(img, (want_w, want_h), interpolation=interp)
    return np.ascontiguousarray(img)


def read_frames(paths: list[str], resolution: tuple[int, int], background=(0.0, 0.0, 0.0)
                ) -> tuple[Iterator[tuple[str, np.ndarray] | FrameError], float | None]:
    """(iterator of frames in order, the video's fps or None). Per-frame problems come as FrameError."""
    images, video = expand(paths)
    if video is not None and video.suffix.lower() in SEQUENCE_EXT:
        return _gif(video, resolution, background), image_files.gif_fps(video)
    if video is not None:
        return _video(video, resolution, background), _video_fps(video)
    return _images(images, resolution, background), None


def size_problem(path: Path) -> str | None:
    """Why the image at `path` must not be decoded, from its header alone (None: fine, or format unknown)."""
    try:
        size = image_files.image_size(path)
    except image_files.ImageTooLarge as e:
        return f"{e}: frames must be {MIN_SIDE} to {MAX_SIDE} pixels a side"
    if size is None:
        return None
    w, h = size
    if min(w, h) < MIN_SIDE or max(w, h) > MAX_SIDE:
        return f"{w}x{h} pixels: frames must be {MIN_SIDE} to {MAX_SIDE} pixels a side"
    return None


def _decode(f: Path) -> np.ndarray | None:
    """RGB(A) pixels of one still image, turned as its EXIF orientation says; None if unreadable."""
    import cv2

    if image_files.orientation(f) != 1:
        try:
            return image_files.decode_oriented(f)
        except ValueError:
            return None
    data = np.fromfile(str(f), np.uint8)
    try:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    except cv2.error:  # OpenCV's own limits (pixels, corrupt streams)
        return None
    if img is not None and img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


def _images(files, resolution, background):
    for f in files:
        problem = size_problem(f)
        if problem:
            yield FrameError(f.name, f"{f.name}: {problem}")
            continue
        img = _decode(f)
        if img is None:
            yield FrameError(f.name, f"{f.name} is not a readable image")
            continue
        try:
            yield f.name, conform(img, resolution, background)
        except ValueError as e:
            yield FrameError(f.name, f"{f.name}: {e}")


def _gif(path: Path, resolution, background):
    problem = size_problem(path)
    if problem:
        raise FramesError(f"{path.name}: {problem}")
    count = 0
    try:
        for rgba in image_files.gif_frames(path):
            label = f"{path.name}#{count}"
            count += 1
            try:
                yield label, conform(rgba, resolution, background)
            except ValueError as e:
                yield FrameError(label, f"{label}: {e}")
    except ValueError as e:  # a damaged file: the frames before the damage stay
        if count == 0:
            raise FramesError(f"{path.name} is not a readable GIF") from None
        yield FrameError(f"{path.name}#{count}", f"{path.name}: {e} at frame {count}")


def _video_fps(path: Path) -> float | None:
    import av

    try:
        with av.open(str(path)) as c:
            rate = c.streams.video[0].average_rate if c.streams.video else None
            return float(rate) if rate else None
    except (av.FFmpegError, IndexError):
        return None


def _video(path: Path, resolution, background):
    import av

    try:
        container = av.open(str(path))
    except av.FFmpegError as e:
        raise FramesError(f"{path.name} is not a readable video: {getattr(e, 'strerror', None) or type(e).__name__}") from None
    with container:
        if not container.streams.video:
            raise FramesError(f"{path.name} has no video stream")
        count = 0
        try:
            for frame in container.decode(video=0):
                label = f"{path.name}#{count}"
                count += 1
                try:
                    yield label, conform(frame.to_ndarray(format="rgb24"), resolution, background)
                except ValueError as e:
                    yield FrameError(label, f"{label}: {e}")
        except av.FFmpegError as e:
            yield FrameError(f"{path.name}#{count}", f"{path.name}: decoding stopped at frame {count}: {e}")
        if count == 0:
            raise FramesError(f"{path.name} holds no frames")
