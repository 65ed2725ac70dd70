"""The job contract in rigfit_proto.job: one definition of options, methods, frame types and states."""

import pytest

from rigfit_proto import job


def test_trainer_options_reexport_the_contract():
    from rigfit_trainer import options
    from rigfit_trainer.methods.base import Budget

    assert options.parse_options is job.parse_options and options.OptionError is job.OptionError
    assert options.JobOptions is job.JobOptions and options.METHODS == job.METHODS
    assert Budget is job.Budget and job.parse_options(None).to_budget() == Budget(300, 120.0, None)


def test_methods_and_defaults():
    assert job.DEFAULT_METHOD in job.METHODS and job.FALLBACK_METHOD in job.METHODS
    assert job.resolve_method(None, {"rig_model": {"exact": True}}) == job.DEFAULT_METHOD
    assert job.resolve_method(None, {}) == job.FALLBACK_METHOD
    assert job.resolve_method("cmaes", {"rig_model": {"exact": True}}) == "cmaes"
    for kind in ("lbs", "linear", "quadratic"):  # an approximate model registration measured
        assert job.resolve_method(None, {"rig_model": {"exact": False, "kind": kind}}) == job.DEFAULT_METHOD
    assert job.resolve_method(None, {"rig_model": {"exact": False}}) == job.FALLBACK_METHOD


def test_frame_types_are_disjoint():
    assert not (job.IMAGE_EXT & job.VIDEO_EXT) and not (job.SEQUENCE_EXT & (job.IMAGE_EXT | job.VIDEO_EXT))
    assert ".png" in job.IMAGE_EXT and ".mp4" in job.VIDEO_EXT and ".gif" in job.SEQUENCE_EXT


@pytest.mark.parametrize("kind, states, ended", [("job", job.JOB_STATES, job.JOB_ENDED),
                                                 ("frame", job.FRAME_STATES, job.FRAME_ENDED)])
def test_table_covers_every_state_and_ended_states_are_final(kind, states, ended):
    table = job.TRANSITIONS[kind]
    assert tuple(table) == states
    for old, to in table.items():
        assert set(to) <= set(states)
        assert (not to) == (old in ended)


@pytest.mark.parametrize("kind, old, new", [
    ("job", "queued", "running"), ("job", "queued", "cancelled"), ("job", "running", "completed"),
    ("job", "running", "failed"), ("job", "running", "cancelled"),
    ("frame", "queued", "active"), ("frame", "active", "active"), ("frame", "active", "done"),
    ("frame", "active", "failed"), ("frame", "active", "queued"),
])
def test_allowed(kind, old, new):
    job.check_transition(kind, old, new)


@pytest.mark.parametrize("kind, old, new, words", [
    ("job", "completed", "running", "cannot go from completed to running"),
    ("job", "cancelled", "queued", "cannot go"),
    ("job", "queued", "completed", "cannot go"),
    ("frame", "done", "queued", "cannot go"),
    ("frame", "queued", "done", "cannot go"),
    ("frame", "queued", "paused", "unknown frame state 'paused'"),
    ("rig", "queued", "active", "unknown kind"),
])
def test_refused(kind, old, new, words):
    with pytest.raises(job.TransitionError, match=words):
        job.check_transition(kind, old, new)


def test_sources():
    assert job.sources("job", "cancelled") == job.JOB_ACTIVE
    assert job.sources("job", "running") == ("queued",)
    assert job.sources("job", "completed") == ("running",)
    assert job.sources("frame", "active") == ("queued", "active")
    assert job.sources("frame", "queued") == ("active",)
    with pytest.raises(job.TransitionError):
        job.sources("job", "paused")
