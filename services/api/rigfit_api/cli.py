"""`rigfit`: the command line of docs/contract.md.

One parser for every verb. Each verb's work lives in its service package and is imported only when
that verb runs (so `rigfit --help` and the gateway never import bpy). Every flag can also come from
the environment as RIGFIT_<FLAG> (`--head-bone` -> RIGFIT_HEAD_BONE); a flag on the command line wins.
Errors: one line on stderr, exit 1 (no traceback unless --debug).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from rigfit_proto.errors import RigfitError, scrub_paths

from . import __version__

class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's error format: usage errors are one line on stderr too (exit 2)."""

    def error(self, message: str):
        self.exit(2, f"rigfit: error: {message} (see `{self.prog} --help`)\n")


def _env(parser: argparse.ArgumentParser) -> None:
    """Defaults from RIGFIT_<FLAG> for every optional flag of `parser`."""
    for action in parser._actions:  # noqa: SLF001 - argparse has no public accessor
        for opt in action.option_strings:
            if opt.startswith("--") and opt not in ("--help",):
                var = "RIGFIT_" + opt[2:].upper().replace("-", "_")
                if var in os.environ:
                    val = os.environ[var]
                    if isinstance(action, argparse._StoreTrueAction):  # noqa: SLF001
                        val = val.strip().lower() in ("1", "true", "yes", "on")
                    elif action.type is not None:
                        try:
                            val = action.type(val)
                        except (TypeError, ValueError):
                            parser.error(f"{var}={val!r} is not a valid value for {opt}")
                    action.default = val
                    action.required = False


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="rigfit", description="Puts an actor's facial performance onto any bone rig.")
    p.add_argument("--version", action="version", version=f"rigfit {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    def add(name: str, help_: str) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.add_argument("--debug", action="store_true", help="show tracebacks")
        sp.add_argument("--verbose", action="store_true", help="show Blender's own output")
        return sp

    r = add("register", "import a rig and register it (registration.json, neutral.png, impact maps)")
    r.add_argument("rig", metavar="RIG", help=".blend, .fbx, .glb, .gltf, .vrm, or a .zip holding one")
    r.add_argument("--out", required=True, metavar="DIR")
    r.add_argument("--armature", metavar="NAME")
    r.add_argument("--head-bone", metavar="NAME")
    r.add_argument("--include", metavar="REGEX", help="bones to consider even if excluded by default")
    r.add_argument("--exclude", metavar="REGEX", help="bones never to use as controls")
    r.add_argument("--resolution", type=int, default=256, help="square render size in pixels (default 256)")
    r.add_argument("--tweakers", action="store_true",
                   help="a control rig's tweakers (e.g. Rigify's Face (Secondary) bones) are controls too")
    r.add_argument("--renderer", choices=("auto", "workbench"), default="auto",
                   help="image path: auto (the offscreen draw where it agrees with Workbench) or workbench")

    d = add("render", "render one pose through the same image path as neutral.png")
    d.add_argument("rig", metavar="RIG_OR_REG")
    d.add_argument("--pose", required=True, metavar="POSE.json")
    d.add_argument("--out", required=True, metavar="IMG.png")

    w = add("renderer", "one render worker pulling work from a broker")
    w.add_argument("--connect", required=True, metavar="ADDR", help="e.g. tcp://127.0.0.1:5555")
    w.add_argument("--curve-dir", metavar="DIR", help="CURVE keys (worker.key_secret, broker.key)")
    w.add_argument("--heartbeat", type=float, default=1.0, metavar="S")
    w.add_argument("--cache", metavar="DIR", help="where fetched rigs are kept (default ~/.cache/rigfit/rigs)")

    f = add("fit", "fit frames (images, folders, or one video) to the rig; writes the animation")
    f.add_argument("rig", metavar="RIG_OR_REG", help="a rig file or a registration folder")
    f.add_argument("frames", nargs="+", metavar="FRAME")
    f.add_argument("--out", required=True, metavar="ANIM", help=".json, .fbx, .bvh, .glb or .blend")
    f.add_argument("--method", metavar="NAME", help="flow (the default for rigs with an exact or approximate rig model), approximator (the default for the others), cmaes or autoencoder")
    f.add_argument("--workers", type=int, default=2, metavar="N", help="render workers of the embedded pool")
    f.add_argument("--broker", metavar="ADDR", help="use an existing render pool instead of starting one")
    f.add_argument("--curve-dir", metavar="DIR", help="CURVE keys (client.key_secret, broker.key) for --broker")
    f.add_argument("--fps", type=float, metavar="F", help="frames per second (default: the video's, else 24)")
    f.add_argument("--start-frame", type=int, default=0, metavar="K")
    f.add_argument("--options", metavar="JSON", help='job options, e.g. {"budget": {"renders": 300}}')
    f.add_argument("--preview", metavar="SHEET.png", help="also write target | fit | difference per frame")

    pr = add("prepare", "train the rig's start encoder (faster, better first guesses for every fit)")
    pr.add_argument("reg", metavar="REG_DIR", help="a registration folder (from rigfit register)")
    pr.add_argument("--renders", type=int, default=2000, metavar="N", help="training renders (default 2000)")
    pr.add_argument("--seconds", type=float, default=60.0, metavar="S", help="training time (default 60)")
    pr.add_argument("--workers", type=int, default=2, metavar="N", help="render workers of the embedded pool")
    pr.add_argument("--broker", metavar="ADDR", help="use an existing render pool instead of starting one")
    pr.add_argument("--curve-dir", metavar="DIR", help="CURVE keys (client.key_secret, broker.key) for --broker")

    b = add("broker", "the render broker between clients and render workers")
    b.add_argument("--bind", required=True, metavar="ADDR", help="e.g. tcp://127.0.0.1:5555")
    b.add_argument("--curve-dir", metavar="DIR", help="CURVE keys; required for a non-loopback bind")
    b.add_argument("--heartbeat", type=float, default=1.0, metavar="S")
    b.add_argument("--max-queue", type=int, default=1024, metavar="N", help="queued batches before BUSY")

    c = add("curve", "CURVE key pairs for broker, workers and clients")
    c.add_argument("action", choices=["keygen"])
    c.add_argument("--out", required=True, metavar="DIR")

    u = add("up", "the whole local stack (gateway, broker, trainer, N render workers) in the foreground")
    u.add_argument("--host", default="127.0.0.1", metavar="H", help="where the gateway listens (default 127.0.0.1)")
    u.add_argument("--port", type=int, default=8000, metavar="P", help="the gateway's port (default 8000)")
    u.add_argument("--workers", type=int, default=2, metavar="N", help="render workers (default 2)")
    u.add_argument("--data", default="rigfit-data", metavar="DIR",
                   help="data directory with the SQLite store (default ./rigfit-data)")
    u.add_argument("--trainers", type=int, default=None, metavar="N",
                   help="trainers, each fitting one frame at a time (default: as many as --workers)")
    u.add_argument("--lease-s", type=float, default=30.0, metavar="S",
                   help="the trainer's frame lease: how soon a frame of a dead trainer is fitted again (default 30)")

    k = add("keys", "API keys for the gateway: create NAME (prints the key once), list, revoke NAME")
    k.add_argument("action", choices=["create", "list", "revoke"])
    k.add_argument("name", nargs="?", metavar="NAME")
    k.add_argument("--data", default="rigfit-data", metavar="DIR",
                   help="data directory (default ./rigfit-data; its SQLite store unless --database)")
    k.add_argument("--database", metavar="URL",
                   help="e.g. postgresql://user:password@host/db (default: SQLite in DATA)")

    t = add("trainer", "a trainer claiming frames from the job store")
    t.add_argument("--broker", required=True, metavar="ADDR", help="the render broker, e.g. tcp://127.0.0.1:5555")
    t.add_argument("--database", metavar="URL", help="the job store (default: SQLite in DATA)")
    t.add_argument("--data", required=True, metavar="DIR", help="the data directory the gateway writes")
    t.add_argument("--curve-dir", metavar="DIR", help="CURVE keys (client.key_secret, broker.key) for --broker")
    t.add_argument("--lease-s", type=float, default=30.0, metavar="S", help="frame lease (default 30)")

    a = add("api", "the gateway (HTTP under /api/v1)")
    a.add_argument("--host", default="127.0.0.1", metavar="H", help="default 127.0.0.1")
    a.add_argument("--port", type=int, default=8000, metavar="P", help="default 8000")
    a.add_argument("--broker", metavar="ADDR", help="the render broker (for the worker count of GET /health)")
    a.add_argument("--database", metavar="URL", help="the job store (default: SQLite in DATA)")
    a.add_argument("--data", required=True, metavar="DIR", help="the data directory (rigs, frames, exports)")
    a.add_argument("--curve-dir", metavar="DIR", help="CURVE keys (client.key_secret, broker.key) for --broker")

    cl = add("client", "studio clients of the HTTP API: `client blender --out DIR` writes the Blender add-on's zip")
    cl.add_argument("kind", choices=["blender"])
    cl.add_argument("--out", required=True, metavar="DIR", help="where to write rigfit-blender-VERSION.zip")

    for sp in sub.choices.values():
        _env(sp)
    return p


def _run(args: argparse.Namespace) -> int:
    if args.command == "register":
        from rigfit_renderer import commands

        if args.resolution < 16 or args.resolution > 4096:
            raise RigfitError("--resolution must be between 16 and 4096")
        summary = commands.register(args.rig, args.out, armature=args.armature, head_bone=args.head_bone,
                                    include=args.include, exclude=args.exclude, resolution=args.resolution,
                                    tweakers=args.tweakers, renderer=args.renderer, verbose=args.verbose)
        print(json.dumps(summary, indent=2))
        for w in summary["warnings"]:
            print(f"rigfit: warning: {w}", file=sys.stderr)
        return 0
    if args.command == "render":
        from rigfit_renderer import commands

        print(commands.render(args.rig, args.pose, args.out, verbose=args.verbose))
        return 0
    if args.command == "renderer":
        from rigfit_renderer import commands

        commands.serve(args.connect, heartbeat_s=args.heartbeat, cache_dir=args.cache, curve_dir=args.curve_dir,
                       verbose=args.verbose)
        return 0
    if args.command == "fit":
        from rigfit_trainer.cli_fit import run_fit

        return run_fit(args.rig, args.frames, args.out, method=args.method, options=args.options,
                       workers=args.workers, broker=args.broker, curve_dir=args.curve_dir, fps=args.fps,
                       start_frame=args.start_frame, preview=args.preview)
    if args.command == "prepare":
        from rigfit_trainer.cli_prepare import run_prepare

        return run_prepare(args.reg, renders=args.renders, seconds=args.seconds, workers=args.workers,
                           broker=args.broker, curve_dir=args.curve_dir)
    if args.command == "broker":
        import signal
        import threading

        from rigfit_renderer.broker import serve

        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        serve(args.bind, curve_dir=args.curve_dir, heartbeat_s=args.heartbeat, max_queue=args.max_queue,
              stop_event=stop)
        return 0
    if args.command == "curve":
        from rigfit_proto.curve import keygen

        for role, path in keygen(args.out).items():
            print(f"{role}: {path} (secret: {path}_secret)")
        return 0
    if args.command == "keys":
        from .keys_cli import run_keys

        return run_keys(args.action, args.name, data=args.data, database=args.database)
    if args.command == "trainer":
        from .trainer_cli import run_trainer_cli

        return run_trainer_cli(broker=args.broker, database=args.database, data=args.data,
                               curve_dir=args.curve_dir, lease_s=args.lease_s)
    if args.command == "api":
        from .serve import run_api

        return run_api(host=args.host, port=args.port, broker=args.broker, database=args.database,
                       data=args.data, curve_dir=args.curve_dir)
    if args.command == "up":
        from .up import run_up

        return run_up(host=args.host, port=args.port, workers=args.workers, data=args.data, lease_s=args.lease_s,
                      trainers=args.trainers, debug=args.debug, verbose=args.verbose)
    if args.command == "client":
        from .client_zip import build_blender_zip

        print(build_blender_zip(args.out))
        return 0
    raise RigfitError(f"`rigfit {args.command}` is not in this version yet")


# imported only by the verbs that need them (rigfit-api does not depend on them: the gateway never imports them)
OPTIONAL_PACKAGES = {"rigfit_trainer": "rigfit-trainer", "rigfit_renderer": "rigfit-renderer"}
BLENDER_VERBS = {"register": "registration failed", "render": "rendering failed"}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # named by the verb's own parser, so the hint points at `rigfit VERB --help`
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))  # noqa: SLF001
        (sub.choices.get(args.command) or parser).error(f"unrecognized arguments: {' '.join(extra)}")
    if not args.command:
        parser.print_help()
        return 2
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.command in BLENDER_VERBS:  # Blender runs in a child: a crash in it is one line too
        from .supervise import in_child

        return in_child(lambda: _guarded(args), BLENDER_VERBS[args.command])
    return _guarded(args)


def _guarded(args: argparse.Namespace) -> int:
    """_run(args) with the CLI's error boundary: typed errors become one line on stderr, exit 1."""
    try:
        return _run(args)
    except KeyboardInterrupt:
        return 130
    except ModuleNotFoundError as e:  # a verb whose package is not installed beside rigfit-api
        package = OPTIONAL_PACKAGES.get((e.name or "").split(".")[0])
        if package is None or args.debug:
            raise
        print(f"rigfit: error: rigfit {args.command} needs the {package} package, which is not installed",
              file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - the boundary: every error is one line; --debug shows the traceback
        if args.debug:
            raise
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if not isinstance(e, (RigfitError, ValueError, OSError)) and not type(e).__module__.startswith("zmq"):
            msg = (f"internal error ({type(e).__name__}: {scrub_paths(msg)[:200]}): run it again with --debug "
                   "for the traceback, and report it with the file if you can")
        print(f"rigfit: error: {msg}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
