"""rigfit_proto.errors: the one-line messages the boundaries (CLI, gateway) pass on: no tracebacks, no paths."""

from __future__ import annotations

import signal

from rigfit_proto.errors import child_error, crash_message, scrub_paths, untraced

BLENDER_TRACE = ('Error: Python: Traceback (most recent call last):\n'
                 '  File "/srv/venv/lib/python3.11/site-packages/bpy/5.0/scripts/addons_core/io_scene_fbx/__init__.py", '
                 'line 236, in execute\n    return import_fbx.load(self, context)\n'
                 "AttributeError: 'NoneType' object has no attribute 'elems'\nLocation: /")


def test_scrub_paths_keeps_file_names_only():
    text = ("source path '/srv/data/rigs/ab/upload/D:/temp/Humans/f001/textures/f001_body_specular.tga' not found, "
            "C:\\tex\\skin.png and \"/etc/passwd\"; relative ../rel/x.png and tex/a.png stay")
    out = scrub_paths(text)
    assert "'f001_body_specular.tga'" in out and "skin.png" in out and '"passwd"' in out
    assert "/srv" not in out and "D:" not in out and "C:" not in out and "../rel/x.png" in out and "tex/a.png" in out


def test_untraced_takes_the_exception_line():
    assert untraced(BLENDER_TRACE) == "AttributeError: 'NoneType' object has no attribute 'elems'"
    assert untraced("Error: Couldn't open file '/tmp/up/rig.fbx' (bad data)\n") == "Error: Couldn't open file 'rig.fbx' (bad data)"
    assert untraced("") == ""


def test_child_error_never_passes_on_a_traceback_or_a_path():
    msg = child_error("noise\n" + BLENDER_TRACE, "registration failed", 1)
    assert msg.startswith("registration failed: AttributeError") and "site-packages" not in msg and "File " not in msg
    assert child_error("rigfit: error: /srv/data/x/rig.glb is empty\n", "x", 1) == "rig.glb is empty"
    assert child_error("", "registration failed (exit 3)", 3) == "registration failed (exit 3)"


def test_a_child_killed_by_a_signal_is_named_as_a_crash():
    msg = child_error("Segmentation fault in /srv/x.py", "registration failed", -signal.SIGSEGV)
    assert msg.startswith("registration failed: the process crashed (SIGSEGV)") and "/srv" not in msg
    assert crash_message(-9, "export") .startswith("export: the process crashed (SIGKILL)")
    assert crash_message(0, "x") is None and crash_message(2, "x") is None and crash_message(None, "x") is None
