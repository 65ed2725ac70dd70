"""Target frames: images, folders (natural order), a video; every bad frame a clear per-frame error."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rigfit_trainer.frames import FrameError, FramesError, read_frames

RES = (256, 256)


def write(path, img):
    assert cv2.imwrite(str(path), img)
    return path


def frames(paths, **kw):
    items, fps = read_frames([str(p) for p in paths], RES, **kw)
    return list(items), fps


def test_folder_natural_order_resample_gray_and_rgba(tmp_path):
    d = tmp_path / "clip"
    d.mkdir()
    for n in (10, 2, 1):
        write(d / f"f{n}.png", np.full((512, 512, 3), n, np.uint8))
    items, fps = frames([d])
    assert [s for s, _ in items] == ["f1.png", "f2.png", "f10.png"] and fps is None
    assert all(img.shape == (256, 256, 3) and img.dtype == np.uint8 for _, img in items)
    gray = write(tmp_path / "g.png", np.full((128, 128), 200, np.uint8))
    rgba = np.zeros((256, 256, 4), np.uint8)
    rgba[..., 2] = 255  # BGR(A) red, fully transparent
    rgba[:128, :, 3] = 255  # top half opaque
    (s1, g), (s2, c) = frames([gray, write(tmp_path / "a.png", rgba)], background=(0.0, 0.0, 1.0))[0]
    assert (g == 200).all()
    assert tuple(c[0, 0]) == (255, 0, 0) and tuple(c[255, 0]) == (0, 0, 255)  # composited on the background


def test_bad_frames_are_named_not_fatal(tmp_path):
    good = write(tmp_path / "good.png", np.zeros((256, 256, 3), np.uint8))
    wide = write(tmp_path / "wide.png", np.zeros((256, 512, 3), np.uint8))
    tiny = write(tmp_path / "tiny.png", np.zeros((1, 1, 3), np.uint8))
    huge = tmp_path / "huge.png"
    write(huge, np.zeros((8000, 8000), np.uint8))
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    items, _ = frames([good, wide, tiny, huge, corrupt])
    assert not isinstance(items[0], FrameError)
    errs = {e.source: e.message for e in items[1:]}
    assert "aspect ratio 512x256" in errs["wide.png"]
    assert "1x1 pixels" in errs["tiny.png"] and "8000x8000 pixels" in errs["huge.png"]
    assert "not a readable image" in errs["corrupt.png"]


def test_frame_lists_that_are_unusable(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FramesError, match="holds no images"):
        frames([tmp_path / "empty"])
    with pytest.raises(FramesError, match="does not exist"):
        frames([tmp_path / "nope.png"])
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(FramesError, match="unknown frame type"):
        frames([tmp_path / "notes.txt"])
    bad_video = tmp_path / "clip.mp4"
    bad_video.write_bytes(b"not a video")
    with pytest.raises(FramesError, match="not a readable video"):
        frames([bad_video])


def test_video_frames_and_fps(tmp_path):
    import av

    path = tmp_path / "clip.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=30)
        s.width = s.height = 256
        s.pix_fmt = "yuv420p"
        for i in range(5):
            img = np.full((256, 256, 3), 40 * i, np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    items, fps = frames([path])
    assert fps == 30 and [s for s, _ in items] == [f"clip.mp4#{i}" for i in range(5)]
    assert abs(int(items[4][1].mean()) - 160) < 6
    empty = tmp_path / "empty.mp4"
    with av.open(str(empty), "w") as c:
        s = c.add_stream("mpeg4", rate=30)
        s.width = s.height = 256
    with pytest.raises(FramesError):
        frames([empty])
