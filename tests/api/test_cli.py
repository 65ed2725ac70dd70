"""The `rigfit` command line itself (services/api/rigfit_api/cli.py), run as the installed command:
help, RIGFIT_<FLAG> environment defaults (a flag wins), and one-line errors for usage mistakes and
verbs that are not in this version yet."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO, subprocess_env

RIGFIT = Path(sys.executable).parent / "rigfit"
KAIJU = REPO / "rigs" / "kaiju" / "kaiju-base.glb"
TIMEOUT_S = 180
PREFIX = "rigfit: error: "



def rigfit(*args, cwd: Path | None = None, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in subprocess_env().items() if not k.startswith("RIGFIT_")}
    base.update(env)
    cmd = [str(RIGFIT), *map(str, args)]
    try:
        return subprocess.run(cmd, cwd=cwd or REPO, env=base, capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"timed out after {TIMEOUT_S} s: {cmd}")


def ctx(proc: subprocess.CompletedProcess) -> str:
    return f"{proc.args}\n--- stdout ---\n{proc.stdout[-2000:]}\n--- stderr ---\n{proc.stderr[-3000:]}"


def assert_clean_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    assert proc.returncode != 0, ctx(proc)
    assert "Traceback" not in proc.stderr + proc.stdout, ctx(proc)
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, f"expected one stderr line: {ctx(proc)}"
    assert lines[0].startswith(PREFIX) and lines[0][len(PREFIX):].strip(), ctx(proc)
    for needle in needles:
        assert needle.lower() in lines[0].lower(), f"{needle!r} not in {lines[0]!r}"
    return lines[0]


def test_cli_is_installed():
    assert RIGFIT.is_file(), f"{RIGFIT} missing: run the README's setup"


def test_help():
    proc = rigfit("--help")
    assert proc.returncode == 0, ctx(proc)
    for verb in ("register", "render", "renderer", "fit"):
        assert verb in proc.stdout
    assert proc.stderr == ""


def test_version():
    proc = rigfit("--version")
    assert proc.returncode == 0 and proc.stdout.startswith("rigfit "), ctx(proc)


def test_register_help_lists_the_flags():
    proc = rigfit("register", "--help")
    assert proc.returncode == 0, ctx(proc)
    for flag in ("RIG", "--out", "--armature", "--head-bone", "--include", "--exclude", "--tweakers",
                 "--debug"):
        assert flag in proc.stdout, flag


@pytest.mark.parametrize("env, on", [({}, False), ({"RIGFIT_TWEAKERS": "yes"}, True), ({"RIGFIT_TWEAKERS": "0"}, False)])
def test_tweakers_switch_and_its_variable(env, on, monkeypatch):
    from rigfit_api import cli

    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert cli.build_parser().parse_args(["register", "x.blend", "--out", "o"]).tweakers is on


def test_render_help_lists_the_flags():
    proc = rigfit("render", "--help")
    assert proc.returncode == 0, ctx(proc)
    for flag in ("RIG_OR_REG", "--pose", "--out"):
        assert flag in proc.stdout, flag


@pytest.mark.parametrize("verb", ["up", "keys", "trainer", "api"])
def test_bad_verb_arguments_are_a_clean_error(verb):
    assert_clean_error(rigfit(verb, "x"), f"rigfit {verb}")


@pytest.mark.parametrize("args, needles", [
    (["register"], ["RIG", "--out"]),                         # required arguments missing
    (["frobnicate"], ["frobnicate"]),                         # unknown verb
    (["register", "x.glb", "--out", "o", "--resolution", "abc"], ["--resolution", "abc"]),
    (["register", "x.glb", "--out", "o", "--bogus"], ["--bogus"]),
    (["render", "x.glb", "--out", "x.png"], ["--pose"]),
    (["fit", "x"], ["--out"]),
    (["broker"], ["--bind"]),
    (["curve", "x", "--out", "o"], ["keygen"]),
    (["client", "--out", "o"], ["kind"]),
    (["client", "maya", "--out", "o"], ["blender"]),
])
def test_usage_errors_are_one_line(args, needles, tmp_path):
    assert_clean_error(rigfit(*args, cwd=tmp_path), *needles)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args, module", [
    (["fit", "rig.glb", "f.png", "--out", "a.json"], "rigfit_trainer.cli_fit"),
    (["prepare", "reg"], "rigfit_trainer.cli_prepare"),
])
def test_a_verb_without_its_package_is_one_line(args, module, monkeypatch, capsys):
    """rigfit-api does not depend on rigfit-trainer: the verbs that fit name it when it is missing."""
    from rigfit_api import cli

    monkeypatch.setitem(sys.modules, module, None)  # as if rigfit-trainer were not installed
    assert cli.main(args) == 1
    err = capsys.readouterr().err.splitlines()
    assert err == [f"rigfit: error: rigfit {args[0]} needs the rigfit-trainer package, which is not installed"]


def test_bad_environment_value_is_one_line(tmp_path):
    proc = rigfit("register", "x.glb", "--out", "o", cwd=tmp_path, RIGFIT_RESOLUTION="abc")
    assert_clean_error(proc, "RIGFIT_RESOLUTION", "abc")


def test_environment_makes_a_required_flag_optional(tmp_path):
    """RIGFIT_OUT stands in for --out: the command gets as far as looking at the (missing) rig."""
    proc = rigfit("register", tmp_path / "missing.glb", cwd=tmp_path, RIGFIT_OUT=str(tmp_path / "o"))
    assert_clean_error(proc, "missing.glb")


def test_resolution_range_is_checked(tmp_path):
    assert_clean_error(rigfit("register", "x.glb", "--out", tmp_path / "o", "--resolution", "8"), "--resolution")


# -- RIGFIT_HEAD_BONE against a real rig ---------------------------------------------------------------
@pytest.fixture(scope="module")
def registrations(tmp_path_factory):
    """kaiju registered three ways, once: default, RIGFIT_HEAD_BONE=Nose, and that plus --head-bone Head."""
    root = tmp_path_factory.mktemp("cli_env")
    runs = {
        "default": ([], {}),
        "env": ([], {"RIGFIT_HEAD_BONE": "Nose"}),
        "flag_wins": (["--head-bone", "Head"], {"RIGFIT_HEAD_BONE": "Nose"}),
    }
    out = {}
    for name, (flags, env) in runs.items():
        folder = root / name
        proc = rigfit("register", KAIJU, "--out", folder, *flags, **env)
        assert proc.returncode == 0, ctx(proc)
        summary = json.loads(proc.stdout)
        reg = json.loads((folder / "registration.json").read_text())
        out[name] = (summary, reg)
    return out


def test_default_head_bone(registrations):
    summary, reg = registrations["default"]
    assert summary["head_bone"] == reg["head_bone"] == "Head"


def test_head_bone_from_environment(registrations):
    summary, reg = registrations["env"]
    assert summary["head_bone"] == reg["head_bone"] == "Nose"
    assert "Nose" not in [c["name"] for c in reg["facial_controls"]]


def test_flag_wins_over_environment(registrations):
    summary, reg = registrations["flag_wins"]
    assert summary["head_bone"] == reg["head_bone"] == "Head"
    assert [c["name"] for c in reg["facial_controls"]] == \
        [c["name"] for c in registrations["default"][1]["facial_controls"]]


def test_unknown_head_bone_from_environment_is_named(tmp_path):
    proc = rigfit("register", KAIJU, "--out", tmp_path / "o", RIGFIT_HEAD_BONE="Nope")
    assert_clean_error(proc, "'Nope'")


def test_an_unexpected_error_is_one_line_and_debug_shows_its_traceback(monkeypatch, capsys):
    """A bug reached by some file (registration's IndexError on a subdivided mesh, now fixed) printed a
    traceback with server paths; every error is one line, and --debug still raises."""
    from rigfit_api import cli

    def bug(args):
        raise KeyError("/srv/secret/rig.blend")
    monkeypatch.setattr(cli, "_run", bug)
    assert cli.main(["keys", "list"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rigfit: error: internal error (KeyError: "), err
    assert "/srv/secret" not in err and "rig.blend" in err and "--debug" in err and "Traceback" not in err
    with pytest.raises(KeyError):
        cli.main(["keys", "list", "--debug"])
