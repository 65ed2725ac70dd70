"""POST /jobs option `bones`: it may name the rig's registered shape keys as "Mesh/Key" (fitted beside the
bones, rigfit_trainer.params), checked against the registration like bone names (no rig, no Blender)."""

from __future__ import annotations

import json

import pytest

from rigfit_api.api.routes.jobs import _options
from rigfit_api.errors import ApiError

REGISTRATION = {"facial_controls": [{"name": "jaw"}, {"name": "brow.L"}],
                "shape_keys": [{"mesh": "Face", "name": "A", "range": [0, 1]}]}


def test_bones_may_name_registered_shape_keys():
    opts = _options(json.dumps({"bones": ["jaw", "Face/A"]}), REGISTRATION)
    assert opts["bones"] == ["jaw", "Face/A"]
    assert _options(json.dumps({"bones": ["Face/A"]}), REGISTRATION)["bones"] == ["Face/A"]
    for wrong in ("Face/B", "A", "Body/A"):
        with pytest.raises(ApiError) as e:
            _options(json.dumps({"bones": ["jaw", wrong]}), REGISTRATION)
        assert e.value.code == "bad_options" and wrong in str(e.value.message)
    with pytest.raises(ApiError):
        _options(json.dumps({"bones": ["Face/A"]}), {"facial_controls": [{"name": "jaw"}], "shape_keys": []})
