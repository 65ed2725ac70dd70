"""POST /rigs form fields become `rigfit register` flags (pure Python, no registration runs): `tweakers` is a
switch, anything but a yes/no word is refused in one line."""

from __future__ import annotations

from pathlib import Path

import pytest

from rigfit_api.errors import Unprocessable
from rigfit_api.registrar import _command, check_options


@pytest.mark.parametrize("value, flag", [("true", True), ("ON", True), ("1", True), ("false", False), ("no", False)])
def test_tweakers_is_a_switch(value, flag):
    check_options({"tweakers": value})
    cmd = _command(Path("rig.blend"), Path("reg"), {"tweakers": value, "head_bone": "head"})
    assert ("--tweakers" in cmd) is flag
    assert "--head-bone=head" in cmd and not any(c.startswith("--tweakers=") for c in cmd)


def test_tweakers_left_out_is_off():
    assert "--tweakers" not in _command(Path("rig.blend"), Path("reg"), {})


@pytest.mark.parametrize("value", ["maybe", "2", "truee"])
def test_other_tweakers_values_are_refused(value):
    with pytest.raises(Unprocessable, match="form field tweakers: must be true or false"):
        check_options({"tweakers": value})
