"""Image textures of a rig: which ones Blender can actually show, and the render settings that follow.

A texture whose file is missing (an FBX naming `D:/temp/.../f001_body.tga`, a zip without its textures)
renders flat magenta in Workbench: worse than no texture, since flow would follow nothing and every frame
would look unlike the deepfake of a textured face. Missing images are taken out of their materials (the
material's own colour shows instead) and named in a warning by file name only (never a path); a rig left
without any image texture is untextured and gets the baked skin pattern (skin_pattern.py). Workbench draws
vertex colours opaque whatever the material's alpha, so under the pattern a mostly transparent mesh (a cornea
or an eye shell, alpha below TRANSPARENT) would hide what is behind it: such meshes are not drawn there.
"""

from __future__ import annotations

from pathlib import Path, PureWindowsPath

import bpy

from rigfit_proto.registration import RenderSettings

TRANSPARENT = 0.5  # a material whose alpha is below this is mostly see-through (sumerian_alien's eyes: 0.215)


def _image_ok(img: bpy.types.Image) -> bool:
    """True when Blender has pixels for the image: packed, generated, or a file that exists."""
    if img.get("rigfit_fenced"):  # a file outside the rig's folder, never read (importer.fence_external_files)
        return False
    if img.packed_file is not None or img.source in ("GENERATED", "VIEWER"):
        return True
    path = bpy.path.abspath(img.filepath, library=img.library) if img.filepath else ""
    return bool(path) and Path(path).is_file()


def _file_name(img: bpy.types.Image) -> str:
    raw = img.filepath or img.name
    return PureWindowsPath(raw).name or Path(raw).name or img.name  # both separators: FBX paths come from Windows


def _image_nodes(meshes: list[str]):
    """Each image texture node with an image, once, of the meshes' materials (meshes and slots share them)."""
    seen: set[int] = set()
    for m in meshes:
        for slot in bpy.data.objects[m].material_slots:
            mat = slot.material
            if mat and mat.use_nodes and mat.node_tree and mat.as_pointer() not in seen:  # not by name: libraries
                seen.add(mat.as_pointer())
                for n in mat.node_tree.nodes:
                    if n.type == "TEX_IMAGE" and n.image is not None:
                        yield n


def drop_missing_images(meshes: list[str]) -> list[str]:
    """Unlink image textures without pixels from the meshes' materials; returns their file names (sorted)."""
    missing: set[str] = set()
    gone: set[str] = set()
    for node in list(_image_nodes(meshes)):
        if not _image_ok(node.image):
            if not node.image.get("rigfit_fenced"):  # those have their own warning already
                missing.add(_file_name(node.image))
            gone.add(node.image.name)
            node.image = None
    for name in gone:  # nothing else shows them: out of the file, so packing does not trip over them
        img = bpy.data.images.get(name)
        if img is not None and img.users == 0:
            bpy.data.images.remove(img)
    return sorted(missing)


def render_settings(meshes: list[str]) -> RenderSettings:
    """Workbench settings: TEXTURE colour when some mesh shows an image texture, else MATERIAL."""
    textured = any(True for _ in _image_nodes(meshes))
    return RenderSettings(engine="BLENDER_WORKBENCH", light="STUDIO", color_type="TEXTURE" if textured else "MATERIAL",
                          aa="OFF", background=(0.0, 0.0, 0.0), view_transform="Standard")


def missing_warning(names: list[str]) -> str:
    shown = ", ".join(names[:6]) + (f" and {len(names) - 6} more" if len(names) > 6 else "")
    return (f"{len(names)} image texture(s) not found, rendered without them: {shown} (put them beside the rig "
            "file, or upload a zip with the textures)")


def _alpha(mat: bpy.types.Material | None) -> float:
    """A material's opacity as its settings say: the viewport alpha, and a Principled BSDF's own Alpha where
    no texture drives it (an FBX import sets only that one); no material: opaque."""
    if mat is None:
        return 1.0
    alpha = float(mat.diffuse_color[3])
    for n in (mat.node_tree.nodes if mat.node_tree else []):
        if n.type == "BSDF_PRINCIPLED" and not n.inputs["Alpha"].is_linked:
            alpha = min(alpha, float(n.inputs["Alpha"].default_value))
    return alpha


def transparent_meshes(names: list[str]) -> list[str]:
    """The meshes whose every material is mostly transparent (alpha < TRANSPARENT), unless that is all of them."""
    see_through = [m for m in names if (slots := bpy.data.objects[m].material_slots)
                   and all(_alpha(s.material) < TRANSPARENT for s in slots)]
    return see_through if len(see_through) < len(names) else []
