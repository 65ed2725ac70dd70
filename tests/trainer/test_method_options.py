"""Method options are typed models (methods/base.py MethodOptions): defaults, bounds and types checked once, at
construction; a refusal is one line naming the option. pipeline.build_method names the method in it."""

import pytest

from rigfit_proto.errors import RigfitError
from rigfit_trainer.methods import approximator, autoencoder, cmaes, flow
from rigfit_trainer.methods.flow_options import FlowOptions
from rigfit_trainer.pipeline import build_method

METHODS = {"approximator": approximator.Method, "cmaes": cmaes.Method, "autoencoder": autoencoder.Method,
           "flow": flow.Method}


@pytest.mark.parametrize("name, options, words", [
    ("flow", {"passes": "8"}, "passes"),  # a string is not a number
    ("flow", {"passes": 8.5}, "passes"),
    ("flow", {"huber": "1"}, "huber"),
    ("flow", {"dis_preset": "slow"}, "dis_preset"),
    ("flow", {"fb_tol": -1}, "fb_tol"),
    ("flow", {"max_points": 2}, "max_points"),
    ("flow", {"passes": True}, "passes"),
    ("approximator", {"reuse_centre": 1}, "reuse_centre"),
    ("approximator", {"start_interval": 1.5}, "start_interval"),
    ("cmaes", {"seed": 1.0}, "seed"),
    ("cmaes", {"popsize": 1}, "popsize"),
    ("autoencoder", {"patience": 0}, "patience"),
    ("autoencoder", {"lr": -1e-3}, "lr"),
])
def test_a_bad_value_is_one_line_naming_the_option(name, options, words):
    with pytest.raises(ValueError) as e:
        METHODS[name](**options)
    msg = str(e.value)
    assert msg.startswith(words) and "\n" not in msg and "pydantic" not in msg and "http" not in msg


@pytest.mark.parametrize("name", METHODS)
def test_an_unknown_option_names_the_known_ones(name):
    with pytest.raises(ValueError, match=r"^unknown option bogus \(known: ") as e:
        METHODS[name](bogus=1)
    assert "\n" not in str(e.value)


def test_whole_numbers_and_defaults():
    o = FlowOptions.parse({"passes": 3.0, "huber": 2})
    assert o.passes == 3 and isinstance(o.passes, int) and o.huber == 2.0 and o.lm_iters == 30
    assert FlowOptions.parse({}).preset == 2 and FlowOptions.parse({"dis_preset": "ultrafast"}).preset == 0
    assert cmaes.Method(popsize=6.0).options.popsize == 6 and cmaes.Method().options.seed == 1
    with pytest.raises(Exception):
        o.passes = 4  # frozen: parsed once


def test_build_method_names_the_method_and_passes_the_context(tmp_path):
    with pytest.raises(RigfitError, match=r"^method flow: passes: "):
        build_method("flow", {"passes": 0}, None)
    ctx = object()
    assert build_method("flow", {"passes": 2}, ctx).ctx is ctx


def test_flow_pixel_lengths_follow_the_resolution():
    """Pixel options are pixels of a 256-pixel frame: at 512 each length doubles and the prior (per px^2 of
    residual) quadruples, options given or defaulted alike; an option that is off stays off; 256 is unchanged."""
    from rigfit_trainer.methods.flow_options import PIXEL_OPTIONS

    given = FlowOptions.parse({"huber": 2.0, "fb_tol": None})
    assert given.at_resolution(256) is given
    at512 = given.at_resolution(512)
    for name in PIXEL_OPTIONS:
        want = None if getattr(given, name) is None else 2 * getattr(given, name)
        assert getattr(at512, name) == pytest.approx(want) if want is not None else getattr(at512, name) is None
    assert at512.huber == pytest.approx(4.0) and at512.fb_tol is None
    assert at512.prior == pytest.approx(4 * given.prior)
    assert at512.passes == given.passes and at512.head_sim_prior == given.head_sim_prior
    assert given.at_resolution(128).blur == pytest.approx(given.blur / 2)
