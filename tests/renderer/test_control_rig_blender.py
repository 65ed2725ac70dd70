"""Control rigs in real Blender: the generated Rigify rig registers the controls an animator keys (primary
face controls by default, tweakers with --tweakers, every other bone with its reason); plain rigs (the sample
rig, kaiju) are not control rigs and get the same candidates with the rules on and off."""

from __future__ import annotations

import json
import subprocess

import pytest

from conftest import REPO, RIG_FILES, rigfit_cli, run_python, subprocess_env
from rigfit_proto.registration import Registration

SCRIPT = REPO / "tests" / "renderer" / "control_rig_script.py"
PRIMARY = ("jaw_master", "chin", "lip.T", "lip.B", "lips.L", "lips.R", "lip.T.L.001", "lip.B.R.001",
           "brow.T.L.001", "brow.T.L.002", "brow.T.L.003", "brow.T.R.002", "lid.T.L.002", "lid.B.L.002",
           "lid.T.R.002", "lid.B.R.002", "nose_master", "master_eye.L", "master_eye.R")
TWEAKERS = ("brow.B.L.001", "lid.T.L.001", "lid.B.R.003", "nose.L", "cheek.T.L.001", "jaw", "ear.L.002")


def facts_of(rig) -> dict:
    proc = run_python([SCRIPT, rig], timeout=300)
    return json.loads(next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))[len("RESULT "):])


@pytest.fixture(scope="module")
def rigify_facts(rigify_blend) -> dict:
    return facts_of(rigify_blend)


@pytest.fixture(scope="module")
def rigify_tweakers(rigify_blend, tmp_path_factory):
    out = tmp_path_factory.mktemp("reg-rigify-tweakers")
    proc = subprocess.run([str(rigfit_cli()), "register", str(rigify_blend), "--out", str(out), "--tweakers"],
                          capture_output=True, text=True, timeout=300, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    return Registration.load(out)


def animator_control(facts: dict) -> bool:
    return facts["custom_shape"] and bool(facts["visible_collections"]) and not facts["hidden"] \
        and not facts["deform"]


def test_rigify_controls_are_what_an_animator_keys(registered, rigify_facts):
    assert rigify_facts["control_rig"]
    reg = Registration.load(registered("rigify"))
    names = [c.name for c in reg.facial_controls]
    facts = rigify_facts["facts"]
    assert not any(n.startswith(("DEF-", "MCH-", "ORG-")) for n in names)
    for n in names:
        assert animator_control(facts[n]), (n, facts[n])
        assert "Face (Secondary)" not in facts[n]["visible_collections"], n  # no tweaker by default
    for n in PRIMARY:
        assert n in names, n
    assert 20 <= len(names) <= 40, names  # the primary face controls, not every bone that moves a vertex
    control = reg.model_extra["control_rig"]
    assert control["tweakers"] is False
    # the head bone (ORG-spine.006) copies the `head` control: the channel model's head row, with its error on
    # held-out poses that also turn the head (of the face height)
    head = control["head_control"]
    assert head["name"] == "head" and animator_control(facts["head"]), head
    assert 0 < head["heldout_mean_face"] < 0.02 and head["heldout_max_face"] < 0.3, head


def test_rigify_excluded_reasons(registered):
    reg = Registration.load(registered("rigify"))
    reasons = {e.name: e.reason for e in reg.excluded_bones}
    for n in TWEAKERS:
        assert reasons[n] == "tweaker (bone collection 'Face (Secondary)'): registered with --tweakers", n
    assert reasons["MCH-jaw_master"] == "control-rig mechanism bone (MCH-/ORG-)"
    assert reasons["DEF-jaw"] == "deform bone of a control rig (DEF-): its controls move it"
    assert reasons["teeth.T"] == "teeth bone" and reasons["tongue_master"] == "tongue bone"
    names = {c.name for c in reg.facial_controls}
    assert not names & set(reasons)  # a bone is a control or excluded, never both


def test_rigify_tweakers_with_the_option(registered, rigify_tweakers, rigify_facts):
    names = [c.name for c in rigify_tweakers.facial_controls]
    default = {c.name for c in Registration.load(registered("rigify")).facial_controls}
    assert default < set(names)
    for n in TWEAKERS:
        assert n in names, n
    for n in names:
        assert animator_control(rigify_facts["facts"][n]), n
    control = rigify_tweakers.model_extra["control_rig"]
    assert control["tweakers"] is True and control["head_control"]["name"] == "head"
    assert not any(e.reason.startswith("tweaker") for e in rigify_tweakers.excluded_bones)


@pytest.mark.parametrize("rig", ["sample", "kaiju"])
def test_plain_rigs_unchanged_by_the_rules(rig, sample_rig_blend):
    out = facts_of(sample_rig_blend if rig == "sample" else RIG_FILES[rig])
    assert not out["control_rig"]
    assert out["rules_on"] == out["rules_off"] == out["rules_on_tweakers"]
    assert out["rules_on"]["kept"]  # the rig has candidates at all


def test_plain_registration_has_no_control_rig_field(registered):
    reg = Registration.load(registered("sample"))
    assert "control_rig" not in (reg.model_extra or {})
