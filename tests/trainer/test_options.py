"""Job options: defaults, --method, and loud refusals of what this version does not support."""

import pytest

from rigfit_trainer.options import OptionError, parse_options, resolve_method


def test_defaults_and_method_flag():
    o = parse_options(None)
    assert o.method is None and o.budget.renders == 300 and o.expressiveness == 1.0 and o.smoothing == 0.0
    o = parse_options('{"method": "cmaes", "budget": {"renders": 50}, "expressiveness": 1.5}', method="autoencoder")
    assert o.method == "autoencoder" and o.budget.renders == 50 and o.to_budget().renders == 50


@pytest.mark.parametrize("text, code, words", [
    ('{"colour": 1}', "option_unsupported", "colour"),
    ('{"smoothing": 1.5}', "bad_options", "smoothing"),
    ('{"head_motion": "maybe"}', "bad_options", "head_motion"),
    ('{"method": "magic"}', "bad_options", "magic"),
    ('{"expressiveness": 3}', "bad_options", "expressiveness"),
    ('{"budget": {"renders": -1}}', "bad_options", "renders"),
    ('{"budget": {"frames": 1}}', "bad_options", "frames"),
    ("[1, 2]", "bad_options", "object"),
    ("{nope", "bad_options", "JSON"),
    ('{"method_options": {"reg_dir": "/etc"}}', "bad_options", "reg_dir"),  # never a folder chosen by a job
    ('{"method_options": {"impact_tree": {}}}', "bad_options", "impact_tree"),
])
def test_refusals(text, code, words):
    with pytest.raises(OptionError) as e:
        parse_options(text)
    assert e.value.code == code and words in e.value.message


def test_head_motion_is_on_by_default():
    assert parse_options(None).head_motion is True
    assert parse_options('{"head_motion": false}').head_motion is False
    assert parse_options('{"head_motion": true}').head_motion is True


def test_smoothing_is_accepted():
    assert parse_options('{"smoothing": 0.5}').smoothing == 0.5


def test_default_method_depends_on_the_rig_model():
    exact = {"rig_model": {"exact": True, "max_error": 1e-7}}
    assert resolve_method(None, exact) == "flow"
    assert resolve_method(None, {"rig_model": {"exact": False, "max_error": 0.08}}) == "approximator"
    assert resolve_method(None, {}) == "approximator"  # registered before rig models existed
    assert resolve_method("cmaes", exact) == "cmaes"


@pytest.mark.parametrize("text, words", [
    ("[" * 100_000 + "]" * 100_000, "deeper than"),
    ('{"a":' * 100_000 + "1" + "}" * 100_000, "deeper than"),
    ('{"method_options": {"x": ' + "[" * 40 + "]" * 40 + "}}", "deeper than"),
    ('{"budget": {"renders": ' + "9" * 5000 + "}}", "too many digits"),
    ('{"smoothing": NaN}', "NaN"),
    ('{"expressiveness": -Infinity}', "Infinity"),
])
def test_hostile_json_is_a_bad_options_error(text, words):
    """Deep nesting (RecursionError in json.loads) and huge integers (ValueError) are refusals, not crashes."""
    with pytest.raises(OptionError) as e:
        parse_options(text)
    assert e.value.code == "bad_options" and words in e.value.message and "\n" not in e.value.message


def test_moderate_nesting_in_method_options_is_fine():
    assert parse_options('{"method_options": {"a": [[[1]]]}}').method_options == {"a": [[[1]]]}
