"""Rig import: any supported file into a fresh Blender scene, with scripts kept off.

Supported: .blend, .fbx, .glb, .gltf, .vrm (a glTF file), or a .zip holding exactly one of them with
its textures/buffers. Contract: `import_rig` leaves the current bpy session holding only that rig,
the chosen armature identified, its skinned meshes listed and all animation detached (the pose is
kept as imported, never reset to rest), meshes parented to bones or deformed through an armature parent
skinned (rigid.py), each mesh evaluating to its own vertices (topology.py). Bad input raises RigImportError
with a one-line message that says what to do.
"""

from __future__ import annotations

import hashlib
import shutil
import stat
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import bpy

from rigfit_proto.errors import untraced

from .errors import RigImportError
from .rigid import add_deform_modifiers, skin_rigid_children
from .topology import keep_vertex_count
from .uri_guard import check_gltf_refs

RIG_EXTENSIONS = (".blend", ".fbx", ".glb", ".gltf", ".vrm")
SUPPORTED = RIG_EXTENSIONS + (".zip",)
MAX_ZIP_UNCOMPRESSED = 2 << 30  # 2 GiB in all
MAX_ZIP_RATIO = 200  # uncompressed / compressed, per entry: more is a zip bomb
MAX_ZIP_ENTRIES = 10_000
MAX_BONES = 5_000  # in the chosen armature: a control rig has ~2,500; probing more takes minutes
MAX_VERTICES = 1_000_000  # deformed by it, all meshes: registration keeps several copies of each in memory


@dataclass
class ImportedRig:
    source: Path  # the file the user gave
    sha256: str
    armature: str  # object name of the chosen armature
    skinned_meshes: list[str]  # mesh objects with an Armature modifier on it
    warnings: list[str] = field(default_factory=list)

    @property
    def armature_object(self) -> bpy.types.Object:
        return bpy.data.objects[self.armature]


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def disable_scripts() -> None:
    """Never run Python carried by user files (text blocks, scripted drivers)."""
    bpy.context.preferences.filepaths.use_scripts_auto_execute = False


def safe_extract(zip_path: Path, dest: Path) -> Path:
    """Extract a zip refusing path escapes, symlinks and bombs; return the one rig file inside."""
    try:
        zf = zipfile.ZipFile(zip_path)
    except (zipfile.BadZipFile, OSError) as e:
        raise RigImportError(f"{zip_path.name} is not a readable zip ({e}): re-create the archive") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > MAX_ZIP_ENTRIES:
            raise RigImportError(f"{zip_path.name} holds {len(infos)} entries (limit {MAX_ZIP_ENTRIES})")
        total = 0
        for info in infos:
            name = info.filename
            parts = Path(name).parts
            if name.startswith(("/", "\\")) or ".." in parts or (parts and ":" in parts[0]):
                raise RigImportError(f"{zip_path.name}: entry {name!r} escapes the archive's folder: refused")
            if stat.S_ISLNK(info.external_attr >> 16):
                raise RigImportError(f"{zip_path.name}: entry {name!r} is a symbolic link: refused")
            total += info.file_size
            if info.compress_size and info.file_size / info.compress_size > MAX_ZIP_RATIO and info.file_size > 1 << 20:
                raise RigImportError(f"{zip_path.name}: entry {name!r} expands {info.file_size // info.compress_size}x "
                                     "(a zip bomb?): refused")
        packed = sum(i.compress_size for i in infos)
        if total > 64 << 20 and total > MAX_ZIP_RATIO * max(packed, 1):  # many small bombs add up too
            raise RigImportError(f"{zip_path.name} expands {total // max(packed, 1)}x to {total >> 20} MiB "
                                 "(a zip bomb?): refused")
        if total > MAX_ZIP_UNCOMPRESSED:
            raise RigImportError(f"{zip_path.name} expands to {total >> 20} MiB (limit {MAX_ZIP_UNCOMPRESSED >> 20} MiB)")
        rigs = [i.filename for i in infos if not i.is_dir() and Path(i.filename).suffix.lower() in RIG_EXTENSIONS
                and not Path(i.filename).name.startswith(("._", "."))]
        if not rigs:
            raise RigImportError(f"{zip_path.name} holds no rig file ({', '.join(RIG_EXTENSIONS)})")
        if len(rigs) > 1:
            raise RigImportError(f"{zip_path.name} holds {len(rigs)} rig files ({', '.join(rigs[:5])}): keep one")
        dest.mkdir(parents=True, exist_ok=True)
        try:
            zf.extractall(dest)
        except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as e:
            # damaged data (bad CRC, broken deflate stream), encrypted or unsupported-method entries
            raise RigImportError(f"{zip_path.name} cannot be extracted ({str(e).splitlines()[0] if str(e) else type(e).__name__}): "
                                 "re-create the archive (unencrypted, deflate or stored)") from None
    return dest / rigs[0]


def _sniff(path: Path) -> None:
    """Check the file's magic bytes against its extension before Blender sees it."""
    size = path.stat().st_size
    if size == 0:
        raise RigImportError(f"{path.name} is empty")
    head = path.open("rb").read(64)
    ext = path.suffix.lower()
    ok = {
        ".glb": head.startswith(b"glTF"),
        ".vrm": head.startswith(b"glTF"),
        ".gltf": head.lstrip().startswith(b"{"),
        ".fbx": head.startswith(b"Kaydara FBX Binary") or head.lstrip().startswith(b";") or b"FBX" in head,
        ".blend": head.startswith(b"BLENDER") or head.startswith(b"\x28\xb5\x2f\xfd") or head.startswith(b"\x1f\x8b"),
    }[ext]
    if not ok:
        raise RigImportError(f"{path.name} is not a {ext} file (its content does not start like one)")


def _run_import(path: Path, workdir: Path) -> None:
    ext = path.suffix.lower()
    try:
        if ext == ".blend":
            # use_scripts=False: registered text blocks and scripted drivers stay off.
            bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False, use_scripts=False)
            disable_scripts()
            return
        bpy.ops.wm.read_factory_settings(use_empty=True)
        disable_scripts()
        if ext == ".fbx":
            result = bpy.ops.import_scene.fbx(filepath=str(path), anim_offset=0)
        else:
            if ext == ".vrm":  # a VRM is a glTF binary; the importer goes by the file name
                glb = workdir / (path.stem + ".glb")
                shutil.copyfile(path, glb)
                path = glb
            result = bpy.ops.import_scene.gltf(filepath=str(path))
    except RuntimeError as e:  # the importer's own error, or a traceback of its Python: one line, no paths
        detail = untraced(str(e)) or "import failed"
        if detail.startswith("Error: "):
            detail = detail[len("Error: "):]
        raise RigImportError(f"Blender could not import {path.name}: {detail[:300]}") from None
    if "FINISHED" not in result:
        raise RigImportError(f"Blender could not import {path.name}: the importer gave up (corrupt file?)")


def _outside(path: str, folder: Path) -> bool:
    try:
        target = Path(path).resolve()
    except (OSError, RuntimeError, ValueError):
        return True
    return target != folder and folder not in target.parents


def fence_external_files(folder: Path) -> list[str]:
    """Keep Blender from reading files outside the rig's folder after an import: a linked library there is
    refused (RigImportError); an image whose file lies there (an FBX or .blend texture by absolute path) becomes
    a blank generated image before anything loads its pixels. Returns the warnings (file names only)."""
    folder = folder.resolve()
    for lib in bpy.data.libraries:
        if _outside(bpy.path.abspath(lib.filepath), folder):
            name = Path(lib.filepath.replace("\\", "/")).name or lib.name
            raise RigImportError(f"the rig links the library {name!r} from outside its folder: refused; "
                                 "make the library local (File > External Data) or send the folder as a .zip")
    fenced = []
    for img in bpy.data.images:
        if img.source not in ("FILE", "SEQUENCE", "MOVIE", "TILED") or img.packed_file is not None or not img.filepath:
            continue
        if _outside(bpy.path.abspath(img.filepath, library=img.library), folder):
            fenced.append(Path(img.filepath.replace("\\", "/")).name or img.name)
            img.source = "GENERATED"
            img["rigfit_fenced"] = True  # no pixels of its own: registration renders without it (textures.py)
    if not fenced:
        return []
    names = ", ".join(sorted(set(fenced))[:10])
    return [f"textures outside the rig's folder were not read: {names} (send them beside the rig, in a .zip)"]


def _deformed_vertices(arm: bpy.types.Object) -> tuple[list[str], int]:
    meshes = [o for o in bpy.data.objects if o.type == "MESH" and any(
        m.type == "ARMATURE" and m.object == arm for m in o.modifiers)]
    return [m.name for m in meshes], sum(len(m.data.vertices) for m in meshes)


def detach_animation(ids) -> None:
    """Drop actions and NLA tracks; the current channel values stay (they ARE the neutral pose)."""
    for idb in ids:
        ad = getattr(idb, "animation_data", None)
        if ad is None:
            continue
        ad.action = None
        for track in list(ad.nla_tracks):
            ad.nla_tracks.remove(track)


def import_rig(path: str | Path, workdir: str | Path, armature: str | None = None) -> ImportedRig:
    """Import `path` into a fresh scene. `workdir` holds temporary files (zip contents, VRM copy)."""
    src = Path(path)
    workdir = Path(workdir)
    if not src.exists():
        raise RigImportError(f"{src} does not exist")
    if src.is_dir():
        raise RigImportError(f"{src} is a folder: give a rig file or a registration folder with registration.json")
    ext = src.suffix.lower()
    if ext not in SUPPORTED:
        raise RigImportError(f"unsupported file type {ext or '(none)'!r} for {src.name}: give one of {', '.join(SUPPORTED)}")
    digest = sha256_of(src)
    rig_file = safe_extract(src, workdir / "unzipped") if ext == ".zip" else src
    _sniff(rig_file)
    check_gltf_refs(rig_file)  # before Blender follows a buffer or image URI out of the folder
    _run_import(rig_file, workdir)
    fenced = fence_external_files(rig_file.parent)

    legacy = add_deform_modifiers()
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    if not arms:
        raise RigImportError(f"{src.name} has no armature: rigfit needs a bone rig (an Armature object)")
    if armature is not None:
        match = [a for a in arms if a.name == armature or a.data.name == armature]
        if not match:
            raise RigImportError(f"no armature named {armature!r} in {src.name}; it has: {', '.join(a.name for a in arms)}")
        arm = match[0]
    else:
        arm = max(arms, key=lambda a: (_deformed_vertices(a)[1], a.name))
    if len(arm.data.bones) > MAX_BONES:
        raise RigImportError(f"armature {arm.name!r} in {src.name} has {len(arm.data.bones)} bones (limit {MAX_BONES}): "
                             "send the character's own rig, without extra armature data")
    rigid = skin_rigid_children(arm)
    topology = keep_vertex_count(_deformed_vertices(arm)[0])
    meshes, nverts = _deformed_vertices(arm)
    if nverts > MAX_VERTICES:
        raise RigImportError(f"the meshes armature {arm.name!r} deforms in {src.name} have {nverts} vertices "
                             f"(limit {MAX_VERTICES}): send a lower-resolution version of the character")
    if nverts == 0:
        raise RigImportError(f"armature {arm.name!r} in {src.name} deforms no mesh (no mesh has an Armature "
                             "modifier on it): rigfit needs a skinned character")
    warnings = list(fenced) + legacy + rigid
    if len(arms) > 1:
        warnings.append(f"{len(arms)} armatures found; using {arm.name!r} (deforms {nverts} vertices); "
                        "pass --armature NAME to choose another")
    ids = [arm, *[bpy.data.objects[m] for m in meshes]]
    ids += [bpy.data.objects[m].data.shape_keys for m in meshes if bpy.data.objects[m].data.shape_keys]
    detach_animation(ids)
    warnings += topology
    return ImportedRig(source=src, sha256=digest, armature=arm.name, skinned_meshes=meshes, warnings=warnings)
