"""The terminal progress of `rigfit fit`: a redrawn bar on a TTY, plain per-frame lines elsewhere.

The bar itself is tqdm's: these tests check what it says (frames, renders, loss, the per-frame lines, a
clean terminal at the end), not its exact bytes."""

import io
import re

from rigfit_trainer.methods.base import Progress
from rigfit_trainer.pipeline import FrameReport
from rigfit_trainer.progress_bar import ProgressBar

LINE0 = "frame 1/4  f0.png  loss 0.50000 (neutral 1.00000, 50% lower)  300 renders  2.0 s\n"


def report(n, seconds=2.0):
    return FrameReport(n, f"f{n}.png", loss=0.5, neutral_loss=1.0, renders=300, seconds=seconds)


def shown(text: str) -> str:
    """What the terminal's last line shows now: the last draw after a carriage return, escapes removed."""
    return [s for s in re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", text).split("\r") if s][-1]


def test_tty_bar_redraws_in_place_and_leaves_a_line_per_frame():
    out = io.StringIO()
    bar = ProgressBar(4, 300, stream=out, tty=True, interval=0.0)
    bar.progress(Progress(iteration=1, renders=150, loss=0.25))
    assert "0/4 frames  frame 1: 150/300 renders, loss 0.25000" in shown(out.getvalue())
    assert "\n" not in out.getvalue()  # redrawn in place: no line written yet
    bar.frame(report(0))
    bar.progress(Progress(iteration=1, renders=300, loss=0.125))
    bar.frame(report(1, seconds=4.0))
    text = out.getvalue()
    assert text.count("\n") == 2 and LINE0 in text and "frame 2/4  f1.png" in text and "4.0 s" in text
    assert "2/4 frames" in shown(text) and "renders" not in shown(text)  # between frames: no current frame
    assert "frame 2: 300/300 renders, loss 0.12500" in text
    bar.close()
    assert shown(out.getvalue()).strip() == ""  # the bar is gone; the frame lines stay
    assert out.getvalue().count("\n") == 2


def test_the_bar_fills_with_the_frames():
    out = io.StringIO()
    bar = ProgressBar(2, 100, stream=out, tty=True, interval=0.0)
    widths = []
    for renders in (0, 50, 100):
        bar.progress(Progress(iteration=1, renders=renders, loss=0.1))
        widths.append(len(shown(out.getvalue()).split("|")[0].strip()))
    assert widths[0] < widths[1] < widths[2]  # half of the first of 2 frames, then all of it
    bar.close()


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
    assert "0 frames  frame 1: 42 renders, loss 0.10000" in shown(out.getvalue())
    bar.frame(report(0))
    assert "frame 1  f0.png  loss 0.50000" in out.getvalue()
    bar.close()


def test_redraws_are_rate_limited():
    out = io.StringIO()
    bar = ProgressBar(3, 300, stream=out, tty=True, interval=60.0)
    bar.progress(Progress(iteration=1, renders=10, loss=0.3))
    bar.progress(Progress(iteration=2, renders=20, loss=0.2))
    assert "20/300 renders" not in out.getvalue()  # the second call came within the interval
    bar.close()
