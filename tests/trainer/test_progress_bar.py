"""The terminal progress of `rigfit fit`: a redrawn bar on a TTY, plain per-frame lines elsewhere."""

import io

from rigfit_trainer.pipeline import FrameReport
from rigfit_trainer.methods.base import Progress
from rigfit_trainer.progress_bar import ProgressBar


def report(n, seconds=2.0):
    return FrameReport(n, f"f{n}.png", loss=0.5, neutral_loss=1.0, renders=300, seconds=seconds)


def test_tty_bar_redraws_in_place_and_leaves_a_line_per_frame():
    out = io.StringIO()
    bar = ProgressBar(4, 300, stream=out, tty=True, interval=0.0)
    bar.progress(Progress(iteration=1, renders=150, loss=0.25))
    assert "frame 1: 150/300 renders" in out.getvalue()
    assert "[" + "#" * 3 + "-" * 21 + "]" in out.getvalue()  # half of the first of 4 frames: 1/8 of 24
    bar.frame(report(0))
    bar.frame(report(1, seconds=4.0))
    text = out.getvalue()
    assert "frame 1/4  f0.png  loss 0.50000 (neutral 1.00000, 50% lower)  300 renders  2.0 s\n" in text
    assert "2/4 frames" in text and "ETA 0:06" in text  # 3 s per frame so far, 2 frames left
    bar.close()
    assert out.getvalue().endswith("\r\x1b[2K")


def test_off_a_tty_only_frame_lines_are_written():
    out = io.StringIO()
    bar = ProgressBar(2, 300, stream=out, tty=False, interval=0.0)
    bar.progress(Progress(iteration=1, renders=10, loss=0.3))
    bar.frame(report(0))
    bar.close()
    assert out.getvalue() == "frame 1/2  f0.png  loss 0.50000 (neutral 1.00000, 50% lower)  300 renders  2.0 s\n"


def test_unknown_totals_still_draw():
    out = io.StringIO()
    bar = ProgressBar(None, None, stream=out, tty=True, interval=0.0)
    bar.progress(Progress(iteration=3, renders=42, loss=0.1))
    assert "0 frames  frame 1: 42 renders" in out.getvalue()
