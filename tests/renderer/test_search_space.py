"""search_space (pure Python): location ranges are sized in the world and given in the bone's own units."""
import pytest

from rigfit_renderer.search_space import LOCATION_FRACTION, ChannelInfo, search_space


@pytest.mark.parametrize("scale", [0.001, 0.01, 0.1, 1.0, 100.0])
def test_location_range_times_its_scale_is_the_same_world_motion(scale):
    loc = search_space(0.25, ChannelInfo(location_scale=scale))["location"]
    for lo, hi in loc:
        assert hi * scale == pytest.approx(LOCATION_FRACTION * 0.25, rel=1e-5)
        assert lo == pytest.approx(-hi)


def test_rotation_does_not_depend_on_units():
    assert (search_space(0.25, ChannelInfo(location_scale=0.01))["rotation_euler_deg"]
            == search_space(0.25, ChannelInfo())["rotation_euler_deg"])


def test_limits_stay_in_bone_units():
    info = ChannelInfo(location_scale=0.01, location_limits=((-0.5, 0.2), None, None))
    (lo, hi), *_ = search_space(0.25, info)["location"]
    assert (lo, hi) == (-0.5, 0.2)  # the limit (bone units) is tighter than the default 1.0 cm each way


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_a_scale_that_is_not_positive_is_refused(bad):
    with pytest.raises(ValueError):
        search_space(0.25, ChannelInfo(location_scale=bad))
