"""rigfit_trainer.timing: counters add up, a disabled timer measures nothing, and spans from two threads
both count."""
import threading
import time

from rigfit_trainer import timing


def test_counters_add_up_and_off_is_a_no_op():
    assert timing.timed("x") is timing.timed("y")  # off: one shared no-op context
    t = timing.enable()
    try:
        for _ in range(3):
            with timing.timed("flow"):
                time.sleep(0.002)
        fn = timing.timed_fn("render", lambda a, b=0: a + b)
        assert fn(1, b=2) == 3 and fn(4) == 4
        snap = t.snapshot()
        assert snap["flow"]["calls"] == 3 and snap["render"]["calls"] == 2
        assert snap["flow"]["wall"] >= 0.006 and 0 <= snap["flow"]["cpu"] <= snap["flow"]["wall"] + 0.01
        assert t.wall("flow") == snap["flow"]["wall"] and t.wall("none") == 0.0
    finally:
        timing.disable()
    with timing.timed("flow"):
        pass
    assert t.snapshot()["flow"]["calls"] == 3  # off again: nothing more counted
    assert timing.active() is None


def test_spans_from_two_threads_both_count():
    t = timing.enable()
    try:
        def work():
            for _ in range(200):
                with timing.timed("solve"):
                    pass

        threads = [threading.Thread(target=work) for _ in range(2)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        assert t.snapshot()["solve"]["calls"] == 400
    finally:
        timing.disable()
