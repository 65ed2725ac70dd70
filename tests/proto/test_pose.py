"""The public pose format: what a pose file may hold and how a wrong one is refused."""
import json
import math

import pytest
from pydantic import ValidationError
from rigfit_proto.pose import BoneChannels, Pose, validation_summary


def _refused(data) -> str:
    with pytest.raises(ValidationError) as info:
        Pose.model_validate(data)
    return validation_summary(info.value)


def test_full_pose_round_trips_through_json():
    pose = Pose(bones={"Chin": BoneChannels(location=[0, 0.01, 0], rotation_quaternion=[1, 0, 0, 0],
                                            scale=[1, 1, 1])},
                shape_keys={"Face/A": 0.4})
    again = Pose.model_validate_json(pose.model_dump_json())
    assert again == pose
    assert again.bones["Chin"].rotation_quaternion == (1.0, 0.0, 0.0, 0.0)
    assert isinstance(again.bones["Chin"].location[0], float)


def test_defaults_mean_neutral():
    assert Pose() == Pose(bones={}, shape_keys={})
    only_rot = Pose.model_validate({"bones": {"Jaw": {"rotation_quaternion": [1, 0, 0, 0]}}})
    assert only_rot.bones["Jaw"].location is None and only_rot.bones["Jaw"].scale is None
    assert only_rot.shape_keys == {}


def test_from_json_file(tmp_path):
    path = tmp_path / "pose.json"
    path.write_text(json.dumps({"bones": {"Chin": {"location": [0, 0, 0.002]}}, "shape_keys": {"Face/A": 1}}))
    pose = Pose.from_json_file(path)
    assert pose.bones["Chin"].location == (0.0, 0.0, 0.002)
    assert pose.shape_keys == {"Face/A": 1.0}
    assert Pose.from_json_file(str(path)) == pose


def test_from_json_file_refuses_nan_literal_and_bad_json(tmp_path):
    nan_file = tmp_path / "nan.json"
    nan_file.write_text('{"bones": {"Chin": {"location": [0, NaN, 0]}}}')
    with pytest.raises(ValidationError) as info:
        Pose.from_json_file(nan_file)
    assert "bones.Chin.location" in validation_summary(info.value)
    broken = tmp_path / "broken.json"
    broken.write_text('{"bones": ')
    with pytest.raises(ValidationError):
        Pose.from_json_file(broken)
    with pytest.raises(OSError):
        Pose.from_json_file(tmp_path / "missing.json")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_channels_are_refused(bad):
    # json.loads accepts NaN / Infinity, so these reach the model as Python floats.
    data = json.loads(json.dumps({"bones": {"Chin": {"rotation_quaternion": [1, 0, bad, 0]}}}))
    msg = _refused(data)
    assert "bones.Chin.rotation_quaternion" in msg and "[2]" in msg and "finite" in msg


def test_non_finite_shape_key_is_refused():
    msg = _refused({"shape_keys": {"Face/A": math.nan}})
    assert "shape_keys" in msg and "'Face/A'" in msg and "finite" in msg


@pytest.mark.parametrize("field, values, n", [("rotation_quaternion", [1, 0, 0], 4),
                                              ("rotation_quaternion", [1, 0, 0, 0, 0], 4),
                                              ("location", [0, 0], 3),
                                              ("scale", [1, 1, 1, 1], 3)])
def test_wrong_lengths_are_refused_clearly(field, values, n):
    msg = _refused({"bones": {"Chin": {field: values}}})
    assert f"bones.Chin.{field}: {field} must have {n} values" in msg
    assert f"got {len(values)}" in msg


def test_zero_quaternion_is_refused():
    assert "non-zero quaternion" in _refused({"bones": {"Chin": {"rotation_quaternion": [0, 0, 0, 0]}}})


def test_unknown_keys_are_refused_not_ignored():
    assert "bones.Chin.rotation_quaternoin" in _refused({"bones": {"Chin": {"rotation_quaternoin": [1, 0, 0, 0]}}})
    assert "frame" in _refused({"frame": 0, "bones": {}})


@pytest.mark.parametrize("bad", ["0.5", True, None, [0.1]])
def test_values_must_be_numbers(bad):
    assert "shape_keys.Face/A" in _refused({"shape_keys": {"Face/A": bad}})
    assert "bones.Chin.location.1" in _refused({"bones": {"Chin": {"location": [0, bad, 0]}}})


def test_empty_names_are_refused():
    assert "bones" in _refused({"bones": {"": {}}})


def test_validation_summary_limits_its_length():
    data = {"bones": {f"B{i}": {"location": [0]} for i in range(10)}}
    msg = _refused(data)
    assert msg.count("must have 3 values") == 3 and msg.endswith("and 7 more")
