"""A fast image path: the evaluated meshes drawn with the GPU module into an offscreen buffer.

`OffscreenView(scene, render)` collects the meshes a Workbench render shows, their materials and their
colour source once; `draw()` evaluates the scene as it stands, draws it from the registered camera and
returns (H, W, 3) uint8 RGB, pixel (0, 0) top-left: the same convention as `render.render_rgb`.

Shading reproduces Workbench's studio lighting (the scene's studio light, view-space lights, specular on or
off, flat or smooth normals from the evaluated mesh, the "Standard" view transform) for the colour types
rigfit registers (MATERIAL, TEXTURE, VERTEX). Workbench stays the reference: registration compares the two
neutral frames (image_path.py) and `bench/render.py` the posed ones (docs/render_path.md). Raises
OffscreenUnavailable where the GPU module cannot draw (the caller falls back to Workbench).
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import gpu
import numpy as np

from rigfit_proto.errors import untraced
from rigfit_proto.registration import RenderSettings

from .offscreen_shader import make_shader


class OffscreenUnavailable(RuntimeError):
    """The GPU module cannot draw here (no context, an unsupported setting): use Workbench."""


SUPPORTED_COLOR = {"MATERIAL", "TEXTURE", "VERTEX", "SINGLE"}
SUPPORTED_LIGHT = {"STUDIO", "FLAT"}
HIDEABLE = {"MESH", "CURVE", "SURFACE", "FONT", "META", "CURVES", "POINTCLOUD", "VOLUME", "GREASEPENCIL"}
FRAME_MARGIN = 0.25  # of the frame's width: triangles with no corner this near the frame are not drawn
LUT_SIZE = 1 << 16  # linear -> display levels: fine enough that every 8-bit level is reached as Blender does


@dataclass
class _Part:
    """One material slot of one mesh: its triangles (an index buffer into the mesh's corners) and surface."""

    ibo: object  # gpu.types.GPUIndexBuf of the slot's triangles (corner indices)
    texture: object  # gpu.types.GPUTexture or None
    roughness: float
    metallic: float
    alpha: float  # < 1: drawn after the opaque parts, blended over them (Workbench's transparent pass)


@dataclass
class _Mesh:
    """One render-visible mesh object: the corners it draws and their static vertex buffer."""

    obj: str
    loops: np.ndarray  # (L,) int: the mesh's corners drawn (those of triangles near the frame)
    loop_vert: np.ndarray  # (L,) int: vertex of each drawn corner
    static: object  # gpu.types.GPUVertBuf of col, uv (filled once); pos, nor get a new buffer per draw
    parts: list[_Part]
    topology: tuple[int, int] = (0, 0)  # (vertices, corners) of the evaluated mesh it was made from
    closed: bool = False  # every edge shared by exactly two faces: its back faces are never seen from outside
    cull_back: bool = False  # back faces not drawn (OffscreenView.choose_culling)


def _format(*attrs: tuple[str, int]) -> gpu.types.GPUVertFormat:
    """A vertex buffer layout of float attributes (name, components), as the shader reads them."""
    fmt = gpu.types.GPUVertFormat()
    for name, size in attrs:
        fmt.attr_add(id=name, comp_type="F32", len=size, fetch_mode="FLOAT")
    return fmt


def _ndc(co: np.ndarray, world: np.ndarray, to_clip: np.ndarray) -> np.ndarray:
    """(N, 3) normalised device x, y and clip w of vertices given in object space."""
    clip = np.c_[co, np.ones(len(co))] @ (to_clip @ world).T
    w = np.maximum(np.abs(clip[:, 3]), 1e-12)
    return np.c_[clip[:, :2] / w[:, None], clip[:, 3]]


def _near_frame(tri: np.ndarray) -> np.ndarray:
    """(T,) bool: triangles ((T, 3 corners, [x, y, w]) in device coordinates) whose bounding box meets the
    frame widened by FRAME_MARGIN on every side, with some corner in front of the camera."""
    bound = 1.0 + 2.0 * FRAME_MARGIN
    lo, hi = tri[:, :, :2].min(axis=1), tri[:, :, :2].max(axis=1)
    return (lo <= bound).all(axis=1) & (hi >= -bound).all(axis=1) & (tri[:, :, 2] > 0).any(axis=1)


def _closed(mesh: bpy.types.Mesh) -> bool:
    """Every edge of the mesh is used by exactly two faces (a closed surface)."""
    if len(mesh.edges) == 0 or len(mesh.polygons) == 0:
        return False
    edge_of_loop = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("edge_index", edge_of_loop)
    return bool((np.bincount(edge_of_loop, minlength=len(mesh.edges)) == 2).all())


def _render_visible(obj: bpy.types.Object, view_layer: bpy.types.ViewLayer) -> bool:
    if obj.type != "MESH" or obj.hide_render or obj.name not in view_layer.objects:
        return False
    return all(not c.hide_render for c in obj.users_collection)


def _image_node(mat: bpy.types.Material | None):
    """The image Workbench's texture colour shows for a material: the active image node, else the first."""
    if mat is None or not mat.use_nodes or mat.node_tree is None:
        return None
    nodes = mat.node_tree.nodes
    active = nodes.active
    if active is not None and active.type == "TEX_IMAGE" and active.image is not None:
        return active
    return next((n for n in nodes if n.type == "TEX_IMAGE" and n.image is not None), None)


def _surface(mat: bpy.types.Material | None) -> dict[str, float]:
    """Workbench's roughness and metallic: the material's (no material, or colour not from it: 0.4 and 0),
    roughness remapped by a square root, both stored in 8 bits."""
    rough, metal, alpha = ((float(mat.roughness), float(mat.metallic), float(mat.diffuse_color[3]))
                           if mat is not None else (0.4, 0.0, 1.0))
    q = lambda v: round(min(max(v, 0.0), 1.0) * 255) / 255  # noqa: E731
    return {"roughness": q(rough ** 0.5), "metallic": q(metal), "alpha": q(alpha)}


def _corner_colours(mesh: bpy.types.Mesh, attribute: str | None) -> np.ndarray | None:
    """(loops, 3) float32 linear colours of a colour attribute (point or corner domain), or None."""
    attrs = mesh.color_attributes
    attr = attrs.get(attribute) if attribute else attrs.active_color
    if attr is None:
        return None
    n = len(attr.data)
    rgba = np.empty(n * 4, np.float32)
    attr.data.foreach_get("color", rgba)
    rgba = rgba.reshape(n, 4)[:, :3]
    if attr.domain == "POINT":
        loop_vert = np.empty(len(mesh.loops), np.int32)
        mesh.loops.foreach_get("vertex_index", loop_vert)
        return rgba[loop_vert]
    return rgba


class OffscreenView:
    """Draws the scene's render-visible meshes from the scene camera (module docstring)."""

    def __init__(self, scene: bpy.types.Scene, render: RenderSettings, *, lean: bool = False) -> None:
        """`lean`: hide from the viewport depsgraph what the draw does not need (render workers, which only
        draw; not where something else reads evaluated meshes: registration, the metric, exports)."""
        if render.color_type not in SUPPORTED_COLOR or render.light not in SUPPORTED_LIGHT or render.cavity:
            raise OffscreenUnavailable(f"no offscreen shading for light {render.light}, colour {render.color_type}")
        if render.view_transform not in ("Standard", "Raw"):
            raise OffscreenUnavailable(f"no offscreen view transform {render.view_transform}")
        self.scene = scene
        self.render = render
        self.lean = lean
        self.width, self.height = scene.render.resolution_x, scene.render.resolution_y
        try:
            self.offscreen = gpu.types.GPUOffScreen(self.width, self.height, format="RGBA32F")
            self.shader = make_shader()
        except Exception as e:  # noqa: BLE001 - any GPU failure means: use Workbench
            raise OffscreenUnavailable(untraced(str(e)) or type(e).__name__) from None
        self._lut: np.ndarray | None = None
        self._lights = self._light_uniforms()
        self._dynamic_format = _format(("pos", 3), ("nor", 3))
        self.meshes = self._collect()

    # -- setup ------------------------------------------------------------------------------
    def _collect(self) -> list[_Mesh]:
        """The render-visible meshes with triangles near the frame. Render-visible meshes hidden in the
        viewport are shown (the draw evaluates the viewport depsgraph). Lean: the other geometry and the
        meshes with nothing near the frame are hidden from it (hide_viewport: never evaluated unless another
        object depends on them; Workbench renders follow hide_render, untouched)."""
        view_layer = bpy.context.view_layer
        for obj in self.scene.objects:
            if obj.type in HIDEABLE:
                shown = _render_visible(obj, view_layer)
                if shown and (obj.hide_viewport or obj.hide_get(view_layer=view_layer)):
                    obj.hide_viewport = False
                    obj.hide_set(False, view_layer=view_layer)
                elif not shown and self.lean:
                    obj.hide_viewport = True
        depsgraph = bpy.context.evaluated_depsgraph_get()
        cam = self.scene.camera
        to_clip = np.array(cam.calc_matrix_camera(depsgraph, x=self.width, y=self.height)
                           @ cam.matrix_world.inverted(), np.float64)
        meshes: list[_Mesh] = []
        for obj in self.scene.objects:
            if _render_visible(obj, view_layer):
                mesh = self._mesh(obj, obj.evaluated_get(depsgraph), to_clip)
                if mesh is not None:
                    meshes.append(mesh)
                elif self.lean:
                    obj.hide_viewport = True
        if not meshes:
            raise OffscreenUnavailable("no render-visible mesh in the frame")
        return meshes

    def _mesh(self, obj: bpy.types.Object, evaluated: bpy.types.Object, to_clip: np.ndarray) -> _Mesh | None:
        mesh = evaluated.data
        tris, nl, nv = len(mesh.loop_triangles), len(mesh.loops), len(mesh.vertices)
        if tris == 0:
            return None
        tri_loops = np.empty(tris * 3, np.int32)
        mesh.loop_triangles.foreach_get("loops", tri_loops)
        mat_index = np.empty(tris, np.int32)
        mesh.loop_triangles.foreach_get("material_index", mat_index)
        all_loop_vert = np.empty(nl, np.int32)
        mesh.loops.foreach_get("vertex_index", all_loop_vert)
        co = np.empty(nv * 3, np.float32)
        mesh.vertices.foreach_get("co", co)
        keep = _near_frame(_ndc(co.reshape(nv, 3), np.array(evaluated.matrix_world, np.float64), to_clip)
                           [all_loop_vert[tri_loops]].reshape(-1, 3, 3))
        if not keep.any():
            return None
        tri_loops, mat_index = tri_loops.reshape(-1, 3)[keep], mat_index[keep]
        loops = np.unique(tri_loops)  # drawn corners, sorted: a triangle's corner -> its index in `loops`
        tri_loops = np.searchsorted(loops, tri_loops).astype(np.int32)
        uv = np.zeros((nl, 2), np.float32)
        if mesh.uv_layers.active is not None:
            mesh.uv_layers.active.uv.foreach_get("vector", uv.reshape(-1))
        uv = uv[loops]
        colour = np.ones((len(loops), 3), np.float32)
        pattern = self.render.skin_pattern.attribute if self.render.skin_pattern else None
        attr = _corner_colours(mesh, pattern) if self.render.color_type == "VERTEX" else None
        attr = attr[loops] if attr is not None else None
        surfaces = []
        slots = obj.material_slots
        for slot in np.unique(mat_index):
            mat = slots[min(int(slot), len(slots) - 1)].material if len(slots) else None
            corners = tri_loops[mat_index == slot]
            texture, base = self._colour_source(mat)
            colour[corners.ravel()] = base if attr is None else attr[corners.ravel()]
            surfaces.append((corners, texture, mat))
        nl = len(loops)
        static = gpu.types.GPUVertBuf(_format(("col", 3), ("uv", 2)), nl)
        static.attr_fill("col", colour)
        static.attr_fill("uv", uv)
        parts = []
        for corners, texture, mat in surfaces:
            ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=corners.astype(np.int32))
            parts.append(_Part(ibo=ibo, texture=texture,
                               **_surface(mat if self.render.color_type in ("MATERIAL", "TEXTURE") else None)))
        return _Mesh(obj=obj.name, loops=loops, loop_vert=all_loop_vert[loops], static=static, parts=parts,
                     topology=(nv, len(all_loop_vert)), closed=_closed(mesh))

    def _colour_source(self, mat) -> tuple[object, np.ndarray]:
        """(texture or None, linear base colour) of a material under the registered colour type."""
        colour_type = self.render.color_type
        if colour_type == "SINGLE":
            return None, np.array(self.scene.display.shading.single_color[:3], np.float32)
        if colour_type == "VERTEX":
            return None, np.full(3, 0.8, np.float32)  # used only where the mesh has no colour attribute
        if colour_type == "TEXTURE":
            node = _image_node(mat)
            if node is not None:
                return gpu.texture.from_image(node.image), np.ones(3, np.float32)
        return None, np.array(mat.diffuse_color[:3] if mat is not None else (0.8, 0.8, 0.8), np.float32)

    def _light_uniforms(self) -> dict[str, gpu.types.Buffer]:
        """The scene's studio light as the shader's uniform arrays (lights in view space)."""
        sh = self.scene.display.shading
        studio = bpy.context.preferences.studio_lights.get(sh.studio_light) or next(
            (s for s in bpy.context.preferences.studio_lights if s.type == "STUDIO"), None)
        dirs, diff, spec = np.zeros((4, 4), np.float32), np.zeros((4, 4), np.float32), np.zeros((4, 4), np.float32)
        ambient = np.zeros(4, np.float32)
        if studio is not None:
            ambient[:3] = studio.light_ambient
            for i, light in enumerate(list(studio.solid_lights)[:4]):
                if light.use:
                    dirs[i, :3] = light.direction
                    diff[i, :3], diff[i, 3] = light.diffuse_color, light.smooth
                    spec[i, :3] = light.specular_color
        arrays = {"light_dir": dirs, "light_diffuse": diff, "light_specular": spec, "ambient": ambient}
        return {k: gpu.types.Buffer("FLOAT", v.size, v.ravel().tolist()) for k, v in arrays.items()}

    def choose_culling(self, poses: list) -> None:
        """Cull back faces of the closed meshes (from outside, a closed surface shows only its front) where
        that changes no pixel of any frame of `poses` (callables that pose the scene; the last one should
        leave it neutral): a check of the winding. Open meshes keep both sides, as Workbench draws them."""
        references = []
        for pose in poses:
            pose()
            references.append(self.draw())
        for m in self.meshes:
            if not m.closed:
                continue
            m.cull_back = True
            for pose, reference in zip(poses, references):
                pose()
                if not np.array_equal(self.draw(), reference):
                    m.cull_back = False
                    break
        poses[-1]()

    # -- drawing ----------------------------------------------------------------------------
    def _batches(self, depsgraph) -> list[tuple[_Part, object, bool]]:
        """(part, batch, cull back faces) in draw order (opaque first): each mesh's evaluated corner
        positions and normals (world space) in a new vertex buffer beside its static one. A mesh whose
        topology changed since the view was made raises RuntimeError (the caller renders with Workbench)."""
        out = []
        for m in self.meshes:
            obj = self.scene.objects[m.obj].evaluated_get(depsgraph)
            mesh = obj.data
            nv, nl = len(mesh.vertices), len(mesh.loops)
            if (nv, nl) != m.topology:
                raise RuntimeError(f"mesh {m.obj!r} changed topology under the pose")
            co = np.empty(nv * 3, np.float32)
            mesh.vertices.foreach_get("co", co)
            nor = np.empty(nl * 3, np.float32)
            mesh.corner_normals.foreach_get("vector", nor)
            nor, nl = nor.reshape(nl, 3)[m.loops], len(m.loops)
            world = obj.matrix_world
            rot = np.array(world.to_3x3(), np.float32)
            normal_rot = np.array(world.to_3x3().inverted_safe().transposed(), np.float32)
            dynamic = gpu.types.GPUVertBuf(self._dynamic_format, nl)
            dynamic.attr_fill("pos", co.reshape(nv, 3)[m.loop_vert] @ rot.T + np.array(world.translation, np.float32))
            dynamic.attr_fill("nor", nor @ normal_rot.T)
            for part in m.parts:
                batch = gpu.types.GPUBatch(type="TRIS", buf=dynamic, elem=part.ibo)
                batch.vertbuf_add(m.static)
                out.append((part, batch, m.cull_back))
        return sorted(out, key=lambda pb: pb[0].alpha < 1.0)

    def draw(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the scene as it stands now."""
        depsgraph = bpy.context.evaluated_depsgraph_get()
        cam = self.scene.camera
        view = cam.matrix_world.inverted()
        proj = cam.calc_matrix_camera(depsgraph, x=self.width, y=self.height)
        batches = self._batches(depsgraph)
        shader = self.shader
        with self.offscreen.bind():
            try:
                fb = gpu.state.active_framebuffer_get()
                fb.clear(color=(*self.render.background, 1.0), depth=1.0)
                gpu.state.depth_test_set("LESS_EQUAL")
                gpu.state.depth_mask_set(True)
                self._uniforms(shader, cam, view, proj)
                for part, batch, cull_back in batches:
                    gpu.state.face_culling_set("BACK" if cull_back else "NONE")
                    if part.alpha < 1.0:
                        gpu.state.depth_mask_set(False)
                        gpu.state.blend_set("ALPHA")
                    shader.uniform_float("roughness", part.roughness)
                    shader.uniform_float("metallic", part.metallic)
                    shader.uniform_float("alpha", part.alpha)
                    shader.uniform_int("use_texture", int(part.texture is not None))
                    if part.texture is not None:
                        shader.uniform_sampler("image", part.texture)
                    batch.draw(shader)
                buf = fb.read_color(0, 0, self.width, self.height, 3, 0, "FLOAT")
            finally:  # the GPU module's state is global: leave it as Blender expects
                gpu.state.blend_set("NONE")
                gpu.state.face_culling_set("NONE")
                gpu.state.depth_test_set("NONE")
                gpu.state.depth_mask_set(False)
        buf.dimensions = self.width * self.height * 3  # the Buffer reports Fortran strides: flatten first
        linear = np.asarray(buf, np.float32).reshape(self.height, self.width, 3)[::-1]
        return self._encode(linear)

    def _uniforms(self, shader, cam, view, proj) -> None:
        shader.bind()
        shader.uniform_float("view", view)
        shader.uniform_float("proj", proj)
        shader.uniform_int("ortho", int(cam.data.type == "ORTHO"))
        shader.uniform_int("flat_light", int(self.render.light == "FLAT"))
        shader.uniform_int("specular", int(self.render.specular))
        for name, values in self._lights.items():
            shader.uniform_vector_float(shader.uniform_from_name(name), values, 4, len(values) // 4)

    def _encode(self, linear: np.ndarray) -> np.ndarray:
        """(H, W, 3) linear float -> uint8 display values of the view transform, through a lookup table."""
        if self._lut is None:
            x = np.linspace(0.0, 1.0, LUT_SIZE, dtype=np.float64)
            if self.render.view_transform == "Standard":
                x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
            self._lut = np.round(x * 255).astype(np.uint8)
        index = np.clip(linear, 0.0, 1.0) * (LUT_SIZE - 1) + 0.5
        return self._lut[index.astype(np.int32)]

