"""Job options: defaults, --method, and loud refusals of what this version does not support."""

import pytest

from rigfit_trainer.options import OptionError, parse_options


def test_defaults_and_method_flag():
    o = parse_options(None)
    assert o.method == "approximator" and o.budget.renders == 300 and o.expressiveness == 1.0
    o = parse_options('{"method": "cmaes", "budget": {"renders": 50}, "expressiveness": 1.5}', method="autoencoder")
    assert o.method == "autoencoder" and o.budget.renders == 50 and o.to_budget().renders == 50


@pytest.mark.parametrize("text, code, words", [
    ('{"colour": 1}', "option_unsupported", "colour"),
    ('{"smoothing": 0.5}', "option_unsupported", "smoothing"),
    ('{"head_motion": true}', "option_unsupported", "head_motion"),
    ('{"method": "magic"}', "bad_options", "magic"),
    ('{"expressiveness": 3}', "bad_options", "expressiveness"),
    ('{"budget": {"renders": -1}}', "bad_options", "renders"),
    ('{"budget": {"frames": 1}}', "bad_options", "frames"),
    ("[1, 2]", "bad_options", "object"),
    ("{nope", "bad_options", "JSON"),
])
def test_refusals(text, code, words):
    with pytest.raises(OptionError) as e:
        parse_options(text)
    assert e.value.code == code and words in e.value.message
