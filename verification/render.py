"""Offscreen rendering of a textured mesh with pyrender (OSMesa by default, EGL selectable).

Each frame draws only the meshes whose bounding box meets the camera's view frustum: pyrender
spends ~0.2 ms of Python per drawn primitive whatever its size, and a view inside the
building sees a fifth of its meshes. A mesh wholly outside the frustum puts no fragment in
the image, so the pixels are those of drawing everything. A lit frame is drawn depth first and
then shaded, so each pixel is shaded once (`depth_prepass`; the same pixels, ~0.6 of the time).

pyrender reads `PYOPENGL_PLATFORM` when it is first imported, so the platform is fixed by the
first `Renderer` a process creates; asking for another one later is an error.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.camera import Camera
from core.pose import Pose

from . import depth_prepass

logger = logging.getLogger("verification")

PLATFORMS = ("osmesa", "egl")
_DEBIAN_PACKAGES = {"osmesa": "libosmesa6 libgl1-mesa-dri", "egl": "libegl1 libgl1-mesa-dri"}


class RenderError(RuntimeError):
    """The offscreen renderer cannot run on this machine."""


def import_pyrender(platform: str | None = None):
    """Import pyrender for `platform`, with errors that name the Debian package to install."""
    platform = platform or os.environ.get("TRUSTLOC_GL", "osmesa")
    if platform not in PLATFORMS:
        raise RenderError(f"unknown GL platform {platform!r}; choose one of {', '.join(PLATFORMS)}")
    current = os.environ.get("PYOPENGL_PLATFORM")
    import sys

    if "pyrender" in sys.modules and current != platform:
        raise RenderError(
            f"pyrender was already imported for {current!r} in this process; "
            f"cannot switch to {platform!r}"
        )
    os.environ["PYOPENGL_PLATFORM"] = platform
    if not hasattr(np, "infty"):  # pyrender still uses np.infty, removed in numpy 2
        setattr(np, "infty", np.inf)  # noqa: B010
    try:
        import pyrender
    except (ImportError, OSError, AttributeError) as err:
        # a missing libOSMesa/libEGL surfaces as an AttributeError deep inside PyOpenGL
        raise RenderError(
            f"cannot load pyrender with {platform}: {err}. Install the Debian packages "
            f"'{_DEBIAN_PACKAGES[platform]}' (apt-get install {_DEBIAN_PACKAGES[platform]}) "
            "and PyOpenGL>=3.1.10"
        ) from None
    _patch_pyrender(pyrender)
    return pyrender


def _patch_pyrender(pyrender) -> None:
    """Three fixes to pyrender 0.1.45, applied once per process (and the speed-ups of
the functions below, and the depth pre-pass of `depth_prepass`).

    Speed: pyrender keys its shader cache by the GL context object; under OSMesa each lookup
    returns a new pointer object that compares unequal, so every primitive recompiled its
    shaders on every frame (~7x slower). The cache is keyed by the context's address instead.
    And it asks GL for a uniform's location each time it sets one (nine a primitive): each
    program keeps its own.

    Determinism: pyrender draws meshes and sums lights in the order of Python sets, i.e. of
    memory addresses, so pixels where two surfaces tie in depth changed between runs. Meshes
    and lights are drawn in the order of their node names instead; the order is kept per
    scene until its set of mesh nodes changes (a mesh's material, hence its transparency, is
    fixed once it is in a `Renderer`'s scene).
    """
    import ctypes
    import types

    import OpenGL.contextdata

    module = pyrender.shader_program
    if getattr(module, "_trustloc_patched", False):
        return

    def sorted_mesh_nodes(self, scene):
        held = scene.__dict__.get("_trustloc_sorted")
        if held is not None and held[0] == scene.mesh_nodes:
            return held[1]
        nodes = sorted(scene.mesh_nodes, key=lambda n: n.name or "")
        solid = [n for n in nodes if not n.mesh.is_transparent]
        ordered = solid + [n for n in nodes if n.mesh.is_transparent]
        scene._trustloc_sorted = (frozenset(scene.mesh_nodes), ordered)
        return ordered

    pyrender.renderer.Renderer._sorted_mesh_nodes = sorted_mesh_nodes
    pyrender.Scene.light_nodes = property(lambda self: sorted(
        self.point_light_nodes | self.spot_light_nodes | self.directional_light_nodes,
        key=lambda n: n.name or ""))

    def context_id():
        context = OpenGL.contextdata.getContext()
        try:
            return ctypes.cast(context, ctypes.c_void_p).value
        except (TypeError, ctypes.ArgumentError):
            return context

    module.OpenGL = types.SimpleNamespace(contextdata=types.SimpleNamespace(getContext=context_id))
    _keep_uniform_locations(module)
    _skip_unchanged_uniforms(module)
    _keep_primitive_programs(pyrender.renderer.Renderer)
    _keep_context_when_unchanged(pyrender.renderer.Renderer)
    _keep_node_poses(pyrender.Scene)
    depth_prepass.install(pyrender)
    module._trustloc_patched = True


def _keep_uniform_locations(module) -> None:
    """`module.glGetUniformLocation` answered from the locations of the program last bound
    (pyrender binds a program before it sets its uniforms); any other program, GL answers."""
    ask_gl, bound = module.glGetUniformLocation, [None]
    bind = module.ShaderProgram._bind

    def bind_and_remember(self):
        bind(self)
        bound[0] = self

    def location(program_id, name):
        program = bound[0]
        if program is None or program._program_id != program_id:
            return ask_gl(program_id, name)
        cache = program.__dict__.setdefault("_trustloc_locations", {})
        if name not in cache:
            cache[name] = ask_gl(program_id, name)
        return cache[name]

    module.ShaderProgram._bind = bind_and_remember
    module.glGetUniformLocation = location


def _keep_primitive_programs(renderer_class) -> None:
    """`Renderer._get_primitive_program` answered per renderer from what decides the program
    (the primitive's buffers, mode and material kind and textures, and the render's flags)
    instead of rebuilding its shader defines for every primitive of every frame."""
    get_program = renderer_class._get_primitive_program

    def kept_program(self, primitive, flags, program_flags):
        material = primitive.material
        key = (primitive.buf_flags, primitive.mode, type(material), material.tex_flags,
               int(flags), int(program_flags))
        programs = self.__dict__.setdefault("_trustloc_programs", {})
        if key not in programs:
            programs[key] = get_program(self, primitive, flags, program_flags)
        return programs[key]

    renderer_class._get_primitive_program = kept_program


def _keep_context_when_unchanged(renderer_class) -> None:
    """`Renderer._update_context` skipped while the scene holds the same meshes and lights
    as at its last call with the same flags: it brings the GL context up to date with them
    (buffers, textures, shadow maps), and gathered every primitive's textures to learn that
    nothing had changed — about a sixth of a PV frame. (A mesh's material is fixed once it is
    in a `Renderer`'s scene, as the kept draw order assumes.)"""
    update_context = renderer_class._update_context

    def update_if_changed(self, scene, flags):
        key = (frozenset(scene.mesh_nodes), frozenset(scene.light_nodes), int(flags))
        held = self.__dict__.get("_trustloc_context")
        if held is not None and held[0] is scene and held[1] == key:
            return
        update_context(self, scene, flags)
        self._trustloc_context = (scene, key)

    renderer_class._update_context = update_if_changed


def _keep_node_poses(scene_class) -> None:
    """`Scene.get_pose` of a node at the top of the scene answered from the pose computed
    for the same matrix object: pyrender asks for the camera's pose and the mesh's once per
    primitive, a graph walk and a matrix product each. `set_pose` and the `matrix` setter
    give a node a new matrix object, and adding or removing a node empties the scene's path
    cache, so either makes the pose be computed again. The pose is handed out read-only
    (pyrender only reads it), which lets the uniform cache know it unchanged by identity."""
    get_pose = scene_class.get_pose

    def kept_pose(self, node):
        path = self._path_cache.get(node)
        held = self.__dict__.setdefault("_trustloc_poses", {}).get(node)
        if held is not None and held[0] is path and held[1] is node._matrix and \
                node in self.nodes:
            return held[2]
        pose = get_pose(self, node)
        path = self._path_cache[node]
        if len(path) == 2 and node._matrix is not None:  # the node, then the world
            pose.flags.writeable = False
            self._trustloc_poses[node] = (path, node._matrix, pose)
        return pose

    scene_class.get_pose = kept_pose


def _skip_unchanged_uniforms(module) -> None:
    """`ShaderProgram.set_uniform` skips a value the program already holds.

    A GL program keeps its uniforms' values until it is relinked (pyrender never relinks
    one), and pyrender sets nine a primitive — the camera's V, P and position, the model
    matrix, the material's factors, the texture unit —, nearly all equal for every primitive
    of a frame: about half of a frame's Python. Each program remembers the value it last set
    per uniform (dtype, shape and bytes, or the scalar and its type); the pixels are those of
    setting every one.
    """
    set_uniform = module.ShaderProgram.set_uniform

    def set_if_changed(self, name, value, unsigned=False):
        held = self.__dict__.setdefault("_trustloc_values", {})
        key = (name, unsigned)
        last = held.get(key, (None, None))
        if isinstance(value, np.ndarray):
            if last[0] is value and not value.flags.writeable:
                return  # the very read-only array set last time (a kept pose)
            snapshot = (value.dtype.str, value.shape, value.tobytes())
            kept = None if value.flags.writeable else value
        else:
            snapshot, kept = (type(value), value), None
        if last[1] != snapshot:
            set_uniform(self, name, value, unsigned)
        held[key] = (kept, snapshot)

    module.ShaderProgram.set_uniform = set_if_changed


@dataclass(frozen=True)
class Lighting:
    """Scene lighting: an ambient term, a directional light and a light carried by the camera."""

    ambient: tuple[float, float, float] = (0.45, 0.45, 0.45)
    sun_direction: tuple[float, float, float] = (0.3, 0.2, -1.0)
    sun_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sun_intensity: float = 2.0
    headlight_intensity: float = 1.5
    headlight_color: tuple[float, float, float] = (1.0, 1.0, 1.0)


NEAR_M, FAR_M = 0.05, 200.0  # the clipping planes of every render
_CONTEXTS = [0]  # GL contexts this process has made (`contexts_made`)


def contexts_made() -> int:
    """How many GL contexts this process has made (a process that made one is not forked:
    `pipeline.synthetic.generate.can_fork`)."""
    return _CONTEXTS[0]


_BOX_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def box_corners(bounds: np.ndarray) -> np.ndarray:
    """The 8 corners (N×8×3) of axis-aligned boxes given as N×2×3 (min, max) bounds."""
    bounds = np.asarray(bounds, np.float64)
    return np.stack([bounds[:, _BOX_CORNERS[:, axis], axis] for axis in range(3)], axis=-1)


def boxes_in_view(corners: np.ndarray, camera: Camera, pose: Pose,
                  near: float = NEAR_M) -> np.ndarray:
    """Which boxes (N×8×3 corners, world) may be seen by `camera` at `pose`: False only where
    all 8 corners lie outside one plane of the view frustum (near, or an image border one
    pixel out), so a box reported False is certainly out of view (the test is conservative:
    a box near a frustum edge may be reported True without being seen)."""
    x, y, z = np.moveaxis(np.asarray(corners, np.float64) @ pose.R.T + pose.t, -1, 0)
    (fx, fy), (cx, cy) = camera.focal_lengths, camera.principal_point
    w, h = camera.width + 1.0, camera.height + 1.0
    outside_planes = (z < near, fx * x + (cx + 1.0) * z < 0, fx * x - (w - cx) * z > 0,
                      fy * y + (cy + 1.0) * z < 0, fy * y - (h - cy) * z > 0)
    return ~np.any([plane.all(axis=1) for plane in outside_planes], axis=0)


def _look_along(direction: Sequence[float]) -> np.ndarray:
    """A pose (object-to-world) whose −Z axis points along `direction`."""
    z = -np.asarray(direction, dtype=np.float64)
    z /= np.linalg.norm(z)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[2]) > 0.9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return pose


class Renderer:
    """Renders colour and depth of a pyrender scene built from trimesh meshes.

    One renderer and one scene are meant to be reused for every frame of a run: creating the
    GL context is the slow part.
    """

    def __init__(self, meshes: Sequence, platform: str | None = None,
                 cull: bool = True, prepass: bool = True) -> None:
        self._pyrender = import_pyrender(platform)
        pr = self._pyrender
        self.scene = pr.Scene(bg_color=np.zeros(4), ambient_light=np.array(Lighting().ambient))
        self.cull = cull  # draw only the meshes in the view frustum (same pixels, faster)
        self.prepass = prepass  # lit frames: depth first, then shade (same pixels, faster)
        self._meshes: list = []  # every pyrender mesh of the scene, in the order added
        self._corners = np.zeros((0, 8, 3))  # their bounding boxes' corners
        self._map_count = self.drawn = 0
        self.passes = 0  # how many passes drew the last colour frame (see depth_prepass)
        for index, mesh in enumerate(meshes):
            self._add(mesh, f"map_{index:05d}")
        self._map_count = len(self._meshes)
        self._camera_node = None
        self._sun = self.scene.add(pr.DirectionalLight(), name="light_0_sun", pose=np.eye(4))
        self._headlight = self.scene.add(pr.DirectionalLight(), name="light_1_head",
                                         pose=np.eye(4))
        self._extra_nodes: list = []
        self._size: tuple[int, int] | None = None
        self._renderer = None

    def add_meshes(self, meshes: Sequence) -> None:
        """Add meshes that `clear_extra()` removes again (e.g. query-time furniture)."""
        for mesh in meshes:
            self._extra_nodes.append(self._add(mesh, f"extra_{len(self._extra_nodes):05d}"))

    def _add(self, mesh, name: str):
        """Add a mesh (trimesh or pyrender, world coordinates) to the scene; its node."""
        mesh = self._to_pyrender(mesh)
        self._meshes.append(mesh)
        self._corners = np.concatenate([self._corners, box_corners(mesh.bounds[None])])
        return self.scene.add(mesh, name=name)

    def _to_pyrender(self, mesh):
        """A pyrender mesh with an opaque, double-sided, diffuse material.

        pyrender turns a trimesh PBR material into an alpha-blended one, which breaks depth
        ordering; the building's surfaces are opaque.
        """
        pr = self._pyrender
        if isinstance(mesh, pr.Mesh):
            return mesh
        material = getattr(mesh.visual, "material", None)
        texture = getattr(material, "baseColorTexture", None)
        if texture is None:
            texture = getattr(material, "image", None)
        if texture is None:
            converted = pr.Mesh.from_trimesh(mesh, smooth=False)
        else:
            opaque = pr.MetallicRoughnessMaterial(
                baseColorTexture=texture, metallicFactor=0.0, roughnessFactor=1.0,
                doubleSided=True, alphaMode="OPAQUE")
            converted = pr.Mesh.from_trimesh(mesh, material=opaque, smooth=False)
        depth_prepass.index_triangles(converted)  # so its triangles can be drawn reversed
        return converted

    def clear_extra(self) -> None:
        for node in self._extra_nodes:
            self.scene.remove_node(node)
        self._extra_nodes = []
        del self._meshes[self._map_count:]
        self._corners = self._corners[: self._map_count]

    def _cull(self, camera: Camera, pose: Pose) -> None:
        """Show only the meshes that may be in view (all of them with `cull` off)."""
        shown = (boxes_in_view(self._corners, camera, pose) if self.cull
                 else np.ones(len(self._meshes), bool))
        for mesh, visible in zip(self._meshes, shown.tolist(), strict=True):
            mesh.is_visible = visible
        self.drawn = int(shown.sum())  # how many meshes the last frame drew

    def _ensure_renderer(self, width: int, height: int) -> None:
        if self._renderer is not None and self._size == (width, height):
            return
        if self._renderer is not None:
            self._renderer.delete()
        try:
            _CONTEXTS[0] += 1
            self._renderer = self._pyrender.OffscreenRenderer(width, height)
        except Exception as err:  # pyrender raises plain Exceptions from the GL layer
            platform = os.environ.get("PYOPENGL_PLATFORM", "osmesa")
            raise RenderError(
                f"cannot create an offscreen {platform} context: {err}. Install the Debian "
                f"packages '{_DEBIAN_PACKAGES.get(platform, '')}'"
            ) from None
        self._size = (width, height)

    def set_lighting(self, lighting: Lighting, camera_pose_gl: np.ndarray) -> None:
        self.scene.ambient_light = np.asarray(lighting.ambient, dtype=np.float64)
        sun = self._sun.light
        sun.color, sun.intensity = np.asarray(lighting.sun_color), lighting.sun_intensity
        self.scene.set_pose(self._sun, _look_along(lighting.sun_direction))
        head = self._headlight.light
        head.color = np.asarray(lighting.headlight_color)
        head.intensity = lighting.headlight_intensity
        self.scene.set_pose(self._headlight, camera_pose_gl)

    def render(self, camera: Camera, pose: Pose, lighting: Lighting | None = None,
               depth_only: bool = False, flat: bool = False):
        """Colour (H×W×3 uint8, RGB) and z-depth (H×W float32 metres, 0 = nothing) at `pose`.

        `camera` follows COLMAP's pixel convention, which is also pyrender's (pixel centres at
        i + 0.5), so its principal point is passed on unchanged. Lens distortion is ignored.
        """
        pr = self._pyrender
        (fx, fy), (cx, cy) = camera.focal_lengths, camera.principal_point
        gl_pose = pose.gl_pose()
        if self._camera_node is None:
            intrinsics = pr.IntrinsicsCamera(fx, fy, cx, cy, znear=NEAR_M, zfar=FAR_M)
            self._camera_node = self.scene.add(intrinsics, pose=gl_pose)
        else:  # moved, not replaced: removing a node empties the scene's cache of node paths
            intrinsics = self._camera_node.camera
            intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy = fx, fy, cx, cy
            self.scene.set_pose(self._camera_node, gl_pose)
        self.set_lighting(lighting or Lighting(), gl_pose)
        self._ensure_renderer(camera.width, camera.height)
        self._cull(camera, pose)
        gl = self._renderer._renderer
        gl.trustloc_prepass, gl.trustloc_passes = self.prepass, 1
        flags = pr.RenderFlags.DEPTH_ONLY if depth_only else pr.RenderFlags.NONE
        if flat:
            flags |= pr.RenderFlags.FLAT
        if depth_only:
            depth = self._renderer.render(self.scene, flags=flags)
            return None, depth.astype(np.float32)
        color, depth = self._renderer.render(self.scene, flags=flags)
        self.passes = gl.trustloc_passes  # 2: the depth pre-pass drew the last frame
        return np.ascontiguousarray(color[..., :3]), depth.astype(np.float32)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
