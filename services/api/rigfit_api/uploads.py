"""Uploads: files streamed to disk under a size limit, zips of frames unpacked safely, frames decoded.

Contract:
- `save_upload(upload, dest, budget)` copies an UploadFile to `dest` in chunks, hashing (sha256) while it
  copies; passing the budget raises 413 `upload_too_large` naming the limit. The caller removes `dest` on
  failure (everything here writes below folders the caller owns and cleans up).
- `extract_zip(path, dest, ...)` refuses archives that are not safe to unpack (422 `zip_unsafe`): entries
  that escape the folder (absolute, `..`, drive letters), symlinks, encrypted entries, more than `max_entries`
  files, declared sizes over the unpack limit or with a compression ratio over `MAX_RATIO` (bombs); the actual
  bytes are counted while unpacking too. Only image entries are kept, in natural order of their names.
- `stage_frames(uploads, work, out_dir, ...)` turns the `frames` files of POST /jobs (images, or one zip of
  images, or one video or GIF) into `out_dir/<n>.png` (RGB at the registration's resolution, composited on
  its background, via rigfit_proto.frames.read_frames) and returns the source labels. Any bad frame fails
  the whole request with a 4xx naming that frame (the caller deletes what was written). Every image's header
  size is checked against `max_image_pixels` before it is decoded (rigfit_proto.image_files.image_size,
  Pillow: the same check `rigfit fit` makes); video streams by their declared size.
"""

from __future__ import annotations

import hashlib
import lzma
import re
import stat
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from starlette.datastructures import UploadFile

from rigfit_proto import image_files
from rigfit_proto.frames import FrameError, FramesError, natural_key, read_frames
from rigfit_proto.job import IMAGE_EXT, SEQUENCE_EXT, VIDEO_EXT

from .errors import PayloadTooLarge, Unprocessable, mb

CHUNK = 1024 * 1024
MAX_RATIO = 200          # a zip entry that inflates more than this (and past BOMB_MIN_BYTES) is refused
BOMB_MIN_BYTES = 1024 * 1024
UNZIP_FACTOR = 4         # unpacked bytes allowed per uploaded byte limit (images barely compress)


class ByteBudget:
    """Bytes left for one request's uploads; `take(n)` raises 413 upload_too_large past the limit."""

    def __init__(self, limit: int, what: str = "max_upload_mb"):
        self.limit, self.used, self.what = limit, 0, what

    def take(self, n: int) -> None:
        self.used += n
        if self.used > self.limit:
            raise PayloadTooLarge(f"the upload is larger than the limit of {mb(self.limit)} ({self.what})")


@dataclass
class SavedUpload:
    path: Path
    filename: str        # the client's file name, made safe (basename, no odd characters)
    size: int
    sha256: str


_SAFE = re.compile(r"[^A-Za-z0-9._+-]+")


def safe_filename(name: str | None, default: str = "upload") -> str:
    """A file name that is safe to join to a folder: the basename, odd characters replaced, never hidden."""
    base = (name or "").replace("\\", "/").rsplit("/", 1)[-1]
    base = _SAFE.sub("_", base).strip("._") or default
    if len(base) > 120:
        stem, dot, ext = base.rpartition(".")
        base = (stem[:100] + dot + ext[:16]) if dot and len(ext) <= 16 else base[:120]
    return base


def label_of(filename: str | None, default: str) -> str:
    """The client's file name as a source label (its basename; control characters dropped)."""
    base = (filename or "").replace("\\", "/").rsplit("/", 1)[-1]
    base = "".join(ch for ch in base if ch.isprintable())[:200]
    return base or default


def save_upload(upload: UploadFile, dest: Path, budget: ByteBudget) -> SavedUpload:
    """Copy `upload` to `dest` (parents made) in chunks under `budget`; (path, name, size, sha256)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256()
    size = 0
    src = upload.file
    src.seek(0)
    with open(dest, "wb") as out:
        while chunk := src.read(CHUNK):
            budget.take(len(chunk))
            size += len(chunk)
            digest.update(chunk)
            out.write(chunk)
    return SavedUpload(dest, safe_filename(upload.filename), size, digest.hexdigest())


# -- file types ------------------------------------------------------------------------------------------------

def sniff(head: bytes) -> str | None:
    """The file type suffix that the first bytes of a file say (for uploads without a usable name)."""
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return ".png"
    if head.startswith(b"\xff\xd8\xff"):
        return ".jpg"
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return ".zip"
    if head.startswith(b"BM"):
        return ".bmp"
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        return ".tif"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return ".webp"
    if head[:4] == b"RIFF" and head[8:12] == b"AVI ":
        return ".avi"
    if head[4:8] == b"ftyp":
        return ".mov" if head[8:10] == b"qt" else ".mp4"
    if head.startswith(b"\x1a\x45\xdf\xa3"):
        return ".mkv"
    if head[:6] in (b"GIF87a", b"GIF89a"):
        return ".gif"
    return None


def kind_of(path: Path, filename: str) -> str:
    """'image', 'video' (a video or a GIF: a sequence of frames) or 'zip' from the name's suffix, else from the
    content; 422 frames_invalid if neither."""
    suffix = Path(filename).suffix.lower()
    if suffix not in IMAGE_EXT | VIDEO_EXT | SEQUENCE_EXT | {".zip"}:
        with open(path, "rb") as f:
            suffix = sniff(f.read(16)) or suffix
    if suffix == ".zip":
        return "zip"
    if suffix in VIDEO_EXT | SEQUENCE_EXT:
        return "video"
    if suffix in IMAGE_EXT:
        return "image"
    raise Unprocessable(f"{filename}: unknown frame type {suffix or '(none)'}: send images "
                        f"({', '.join(sorted(IMAGE_EXT))}), one zip of images, one video or one GIF", "frames_invalid")


def suffix_for(path: Path, filename: str, kind: str) -> str:
    suffix = Path(filename).suffix.lower()
    ok = IMAGE_EXT if kind == "image" else VIDEO_EXT | SEQUENCE_EXT if kind == "video" else {".zip"}
    if suffix in ok:
        return suffix
    with open(path, "rb") as f:
        return sniff(f.read(16)) or next(iter(sorted(ok)))


# -- image headers -----------------------------------------------------------------------------------------------

def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the file's header without decoding it (Pillow, the check `rigfit fit` uses too);
    None when the format is not recognised or the header is cut short."""
    try:
        return image_files.image_size(path)
    except image_files.ImageTooLarge:
        return None


def check_pixels(path: Path, label: str, max_pixels: int) -> None:
    """422 image_too_large when the image at `path` has more than `max_pixels` pixels, from its header alone.
    A file Pillow cannot identify is left to read_frames, which names it."""
    try:
        size = image_files.image_size(path)
    except image_files.ImageTooLarge as e:
        raise Unprocessable(f"{label}: {e}, more than the limit of {max_pixels} pixels (max_image_pixels)",
                            "image_too_large") from None
    if size is None:
        return
    w, h = size
    if w * h > max_pixels:
        raise Unprocessable(f"{label}: {w}x{h} pixels is more than the limit of {max_pixels} pixels "
                            "(max_image_pixels)", "image_too_large")


# -- zips --------------------------------------------------------------------------------------------------------

@dataclass
class ZipLimits:
    max_entries: int
    max_bytes: int       # total unpacked bytes of the kept entries


def _unsafe(message: str) -> Unprocessable:
    return Unprocessable(message, "zip_unsafe")


def _entry_name(info: zipfile.ZipInfo) -> str:
    name = info.filename.replace("\\", "/")
    parts = name.split("/")
    if name.startswith("/") or (parts and re.match(r"^[A-Za-z]:", parts[0])) or ".." in parts:
        raise _unsafe(f"zip entry {info.filename!r} points outside the archive's folder")
    return name


def extract_zip(path: Path, dest: Path, limits: ZipLimits, filename: str = "the zip") -> list[tuple[str, Path]]:
    """Unpack the image entries of the zip at `path` below `dest`: [(entry name, file)] in natural order."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise Unprocessable(f"{filename} is not a readable zip: {e}", "zip_invalid") from None
    with zf:
        kept: list[tuple[str, zipfile.ZipInfo]] = []
        files = 0
        for info in zf.infolist():
            name = _entry_name(info)
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise _unsafe(f"zip entry {info.filename!r} is a symbolic link: send plain files")
            if info.is_dir():
                continue
            if info.flag_bits & 0x1:
                raise _unsafe(f"zip entry {info.filename!r} is encrypted: send an archive without a password")
            files += 1
            if files > limits.max_entries:
                raise Unprocessable(f"{filename} holds more than {limits.max_entries} files (max_frames)",
                                    "too_many_frames")
            base = name.rsplit("/", 1)[-1]
            if name.startswith("__MACOSX/") or base.startswith(".") or Path(base).suffix.lower() not in IMAGE_EXT:
                continue
            kept.append((name, info))
        declared = sum(i.file_size for _, i in kept)
        if declared > limits.max_bytes:
            raise _unsafe(f"{filename} unpacks to {mb(declared)}, more than the limit of {mb(limits.max_bytes)}")
        for name, info in kept:
            if info.file_size > BOMB_MIN_BYTES and info.file_size > MAX_RATIO * max(info.compress_size, 1):
                raise _unsafe(f"zip entry {name!r} inflates {info.file_size // max(info.compress_size, 1)} times "
                              f"(more than {MAX_RATIO}): refused as a zip bomb")
        kept.sort(key=lambda item: natural_key(item[0]))
        out: list[tuple[str, Path]] = []
        total = 0
        for i, (name, info) in enumerate(kept):
            target = dest / str(i) / safe_filename(name.rsplit("/", 1)[-1], f"frame{i}{Path(name).suffix}")
            target.parent.mkdir(parents=True, exist_ok=True)
            written = 0
            try:
                with zf.open(info) as src, open(target, "wb") as dst:
                    while chunk := src.read(CHUNK):
                        written += len(chunk)
                        total += len(chunk)
                        if written > info.file_size or total > limits.max_bytes:
                            raise _unsafe(f"zip entry {name!r} unpacks to more bytes than the archive declares")
                        dst.write(chunk)
            except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, RuntimeError, OSError,
                    EOFError, ValueError, zlib.error, lzma.LZMAError) as e:  # corrupt or unsupported streams
                raise Unprocessable(f"zip entry {name!r} cannot be unpacked: {e}", "zip_invalid") from None
            out.append((name, target))
    return out


# -- frames ------------------------------------------------------------------------------------------------------

@dataclass
class StagedFrames:
    sources: list[str] = field(default_factory=list)   # one label per frame written, in order
    fps: float | None = None                           # the video's frame rate, if a video was sent


@dataclass
class FrameLimits:
    max_frames: int
    max_image_pixels: int
    max_unzip_bytes: int


def _frames_invalid(message: str) -> Unprocessable:
    return Unprocessable(message, "frames_invalid")


def _write_png(path: Path, rgb) -> None:
    import cv2

    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"cannot write {path}")


def stage_frames(uploads: list[UploadFile], work: Path, out_dir: Path, *, resolution: tuple[int, int],
                 background: tuple[float, float, float], limits: FrameLimits, budget: ByteBudget) -> StagedFrames:
    """Save, check and decode the `frames` files into out_dir/<n>.png (n from 0); see the module docstring."""
    if not uploads:
        raise _frames_invalid("send one or more `frames` files: images, one zip of images, or one video")
    if len(uploads) > limits.max_frames:
        raise Unprocessable(f"{len(uploads)} frames is more than the limit of {limits.max_frames} (max_frames)",
                            "too_many_frames")
    saved: list[tuple[str, Path, str]] = []  # (label, path, kind)
    for i, up in enumerate(uploads):
        name = safe_filename(up.filename, f"frame{i}")
        raw = save_upload(up, work / "in" / str(i) / name, budget)
        kind = kind_of(raw.path, name)
        path = raw.path
        want = suffix_for(path, name, kind)
        if path.suffix.lower() != want:  # read_frames goes by the suffix
            path = path.rename(path.with_name(path.name + want))
        saved.append((label_of(up.filename, name), path, kind))
    kinds = {k for _, _, k in saved}
    if len(saved) > 1 and kinds - {"image"}:
        raise _frames_invalid("send images, or ONE zip of images, or ONE video, not a mix")
    out_dir.mkdir(parents=True, exist_ok=True)
    label, path, kind = saved[0]
    if kind == "video":
        return _stage_video(label, path, out_dir, resolution, background, limits)
    if kind == "zip":
        entries = extract_zip(path, work / "zip", ZipLimits(limits.max_frames, limits.max_unzip_bytes), label)
        if not entries:
            raise _frames_invalid(f"{label} holds no images ({', '.join(sorted(IMAGE_EXT))})")
        images = entries
    else:
        images = [(lbl, p) for lbl, p, _ in saved]
    return _stage_images(images, out_dir, resolution, background, limits)


def _stage_images(images: list[tuple[str, Path]], out_dir: Path, resolution, background,
                  limits: FrameLimits) -> StagedFrames:
    for label, p in images:
        check_pixels(p, label, limits.max_image_pixels)
    try:
        items, _ = read_frames([str(p) for _, p in images], resolution, background)
        staged = StagedFrames()
        for n, item in enumerate(items):
            label, p = images[n]
            if isinstance(item, FrameError):
                msg = item.message.replace(p.name, label) if p.name != label else item.message
                raise Unprocessable(f"frame {n} ({label}): {msg.removeprefix(label + ': ')}", "frame_invalid")
            _write_png(out_dir / f"{n}.png", item[1])
            staged.sources.append(label)
    except FramesError as e:
        raise _frames_invalid(str(e)) from None
    return staged


def _video_probe(path: Path, label: str, limits: FrameLimits) -> None:
    import av

    if path.suffix.lower() in SEQUENCE_EXT:  # a GIF: its header, through the check every image gets
        check_pixels(path, label, limits.max_image_pixels)
        return
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise _frames_invalid(f"{label} has no video stream")
            s = c.streams.video[0]
            w, h = s.codec_context.width, s.codec_context.height
            if w and h and w * h > limits.max_image_pixels:
                raise Unprocessable(f"{label}: {w}x{h} pixels is more than the limit of {limits.max_image_pixels} "
                                    "pixels (max_image_pixels)", "image_too_large")
            if s.frames and s.frames > limits.max_frames:
                raise Unprocessable(f"{label} holds {s.frames} frames, more than the limit of {limits.max_frames} "
                                    "(max_frames)", "too_many_frames")
    except av.FFmpegError as e:
        raise _frames_invalid(f"{label} is not a readable video: {getattr(e, 'strerror', None) or type(e).__name__}") from None


def _stage_video(label: str, path: Path, out_dir: Path, resolution, background, limits: FrameLimits) -> StagedFrames:
    import av

    _video_probe(path, label, limits)
    staged = StagedFrames()
    try:
        items, fps = read_frames([str(path)], resolution, background)
        staged.fps = fps
        for n, item in enumerate(items):
            if n >= limits.max_frames:
                raise Unprocessable(f"{label} holds more than {limits.max_frames} frames (max_frames)",
                                    "too_many_frames")
            if isinstance(item, FrameError):
                raise Unprocessable(f"frame {n} ({label}#{n}): {item.message.replace(path.name, label)}",
                                    "frame_invalid")
            _write_png(out_dir / f"{n}.png", item[1])
            staged.sources.append(f"{label}#{n}")
    except FramesError as e:
        raise _frames_invalid(str(e).replace(path.name, label)) from None
    except av.FFmpegError as e:
        raise _frames_invalid(f"{label} is not a readable video: {getattr(e, 'strerror', None) or type(e).__name__}") from None
    if not staged.sources:
        raise _frames_invalid(f"{label} holds no frames")
    return staged
