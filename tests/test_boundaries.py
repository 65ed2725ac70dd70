"""Package boundaries: only the render worker's Blender modules import bpy; the gateway imports no trainer.

Each check imports modules in a FRESH interpreter (bpy is process-global: once any test imports it,
this process can no longer tell) and reports whether 'bpy' ended up in sys.modules.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO, subprocess_env

PROBE = r"""
import importlib, json, sys
mods = sys.argv[1:]
for m in mods:
    importlib.import_module(m)
extra = {}
if "rigfit_api.cli" in mods:  # building the parser and failing a store verb must not pull bpy in either
    from rigfit_api import cli
    cli.build_parser()
    import contextlib, io, tempfile
    with contextlib.redirect_stderr(io.StringIO()), tempfile.TemporaryDirectory() as tmp:
        extra["fit_rc"] = cli.main(["keys", "revoke", "nobody", "--data", tmp])
print("PROBE " + json.dumps({"bpy": "bpy" in sys.modules, **extra,
                             "renderer_mods": sorted(k for k in sys.modules if k.startswith("rigfit_renderer"))}))
"""


def probe(*modules: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", PROBE, *modules], cwd=REPO, env=subprocess_env(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"import of {modules} failed:\n{proc.stderr[-3000:]}"
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("PROBE "))
    return json.loads(line[len("PROBE "):])


def test_proto_trainer_api_do_not_import_bpy():
    got = probe("rigfit_proto", "rigfit_proto.pose", "rigfit_proto.registration", "rigfit_proto.messages",
                "rigfit_proto.protocol", "rigfit_proto.framing", "rigfit_proto.errors",
                "rigfit_proto.client", "rigfit_proto.bundle", "rigfit_proto.curve", "rigfit_proto.job",
                "rigfit_proto.frames", "rigfit_proto.image_files", "rigfit_proto.smoothing", "rigfit_proto.children",
                "rigfit_trainer", "rigfit_trainer.fit", "rigfit_trainer.cli_fit", "rigfit_trainer.local_pool",
                "rigfit_trainer.options", "rigfit_trainer.frames", "rigfit_trainer.params",
                "rigfit_trainer.methods.approximator", "rigfit_trainer.methods.cmaes",
                "rigfit_api", "rigfit_api.cli", "rigfit_api.keys_cli", "rigfit_api.serve",
                "rigfit_api.trainer_cli", "rigfit_api.up")
    assert got["bpy"] is False
    assert got["fit_rc"] != 0
    assert got["renderer_mods"] == [], "rigfit_api.cli imported renderer modules before a verb needed them"


@pytest.mark.parametrize("module", ["rigfit_api", "rigfit_api.cli", "rigfit_trainer", "rigfit_proto"])
def test_each_light_package_alone(module):
    assert probe(module)["bpy"] is False


PURE_RENDERER = ["rigfit_renderer", "rigfit_renderer.naming", "rigfit_renderer.search_space",
                 "rigfit_renderer.geometry", "rigfit_renderer.errors", "rigfit_renderer.worker",
                 "rigfit_renderer.broker", "rigfit_renderer.rig_store", "rigfit_renderer.rig_cache",
                 "rigfit_renderer.control_rig", "rigfit_renderer.candidates"]


def test_renderer_pure_parts_do_not_import_bpy():
    assert probe(*PURE_RENDERER)["bpy"] is False


@pytest.mark.parametrize("module", PURE_RENDERER)
def test_each_pure_renderer_module_alone(module):
    assert probe(module)["bpy"] is False


def test_renderer_engine_imports_bpy():
    """The positive control: the probe does see bpy when a module really imports it."""
    assert probe("rigfit_renderer.engine")["bpy"] is True


GATEWAY = ["rigfit_api.main", "rigfit_api.api.routes.jobs", "rigfit_api.api.routes.rigs",
           "rigfit_api.api.routes.health", "rigfit_api.api.routes.page", "rigfit_api.api.deps",
           "rigfit_api.api.schemas", "rigfit_api.api.events", "rigfit_api.store",
           "rigfit_api.uploads", "rigfit_api.errors", "rigfit_api.settings", "rigfit_api.exporter",
           "rigfit_api.registrar", "rigfit_api.serve"]
HEAVY = ("torch", "cma", "rigfit_trainer", "bpy", "rigfit_renderer")
HEAVY_PROBE = r"""
import importlib, json, sys
for m in sys.argv[2:]:
    importlib.import_module(m)
if sys.argv[1] == "app":  # building the app (routes, store, settings) must not pull them in either
    import tempfile
    from rigfit_api.main import create_app
    from rigfit_api.settings import Settings
    with tempfile.TemporaryDirectory() as tmp:
        create_app(Settings(data=tmp))
print("PROBE " + json.dumps(sorted(k for k in sys.modules if k.split(".")[0] in %r)))
""" % (HEAVY,)


def heavy_modules(*modules: str, app: bool = False) -> list[str]:
    proc = subprocess.run([sys.executable, "-c", HEAVY_PROBE, "app" if app else "-", *modules], cwd=REPO,
                          env=subprocess_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"import of {modules} failed:\n{proc.stderr[-3000:]}"
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("PROBE "))
    return json.loads(line[len("PROBE "):])


def test_gateway_imports_neither_trainer_nor_torch_nor_cma():
    """The gateway takes the job contract from rigfit_proto.job, frames and smoothing from rigfit_proto."""
    assert heavy_modules("rigfit_api.main", app=True) == []
    assert heavy_modules(*GATEWAY) == []


def test_job_contract_and_cli_parser_are_light():
    assert heavy_modules("rigfit_proto.job", "rigfit_proto.frames", "rigfit_proto.smoothing") == []
    assert heavy_modules("rigfit_api.cli", "rigfit_api.trainer_cli", "rigfit_api.keys_cli", "rigfit_api.up") == []


def test_heavy_probe_sees_the_trainer():
    """The positive control: a module that does import the trainer is seen."""
    got = heavy_modules("rigfit_trainer.fit", "rigfit_trainer.rig_model")
    assert "rigfit_trainer.fit" in got and "torch" in got
