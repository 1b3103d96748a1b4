"""A depth pre-pass for pyrender's lit colour frames: the same pixels, shaded once each.

llvmpipe (Mesa's CPU rasterizer, under OSMesa and EGL here) tests depth before it runs the
fragment shader, so a surface drawn behind one already drawn costs nothing to shade — but
pyrender draws in a fixed order (by node name, for determinism), so in a view through a door
most of the far rooms are shaded and then painted over. Drawing every mesh's depth first
(a trivial shader) and then the lit pass with depth test `EQUAL` and no depth writes shades
each sample once: a lit 640 × 480 frame of the synthetic building takes ~0.57 of the time.

Why the pixels are exactly those of one pass with depth test `LESS`:
- the depth buffer after the pre-pass holds each sample's minimum depth, which does not
  depend on the order of drawing, computed by `mesh_depth.vert` as `((P·V)·M)·inst_m·v`, the
  same expression, in the same order, as `mesh.vert` (tested: depths bit-identical);
- with `LESS`, a sample shows the first fragment drawn at its minimum depth (later ones at
  the same depth fail the test); with `EQUAL` and no depth writes every fragment at the
  minimum passes and the last one drawn stays. So the lit pass draws the meshes in reverse
  order and each mesh's triangles in reverse order (a second element buffer per primitive,
  each triangle's own vertex order kept): its last fragment at a sample is the single
  pass's first. Coplanar surfaces (a door in its wall) tie like this on a few pixels a frame.
A frame with anything this does not cover — a transparent or wireframe material, instanced
or non-triangle primitives, a primitive without its reversed buffer, any render flag but
OFFSCREEN — is drawn by pyrender's own single pass.
"""

from __future__ import annotations

import ctypes

import numpy as np

# the element buffer of a primitive's triangles in reverse order, set by `_add_to_context`
REVERSED = "_trustloc_reversed_elements"
MAX_VERTICES = 2 ** 24  # pyrender keeps indices as float32: exact below 2^24


def index_triangles(mesh) -> None:
    """Give each non-indexed triangle primitive of a pyrender `mesh` the indices 0, 1, 2, …
    (the same triangles drawn in the same order), so its triangles can be drawn reversed."""
    for primitive in mesh.primitives:
        count = len(primitive.positions)
        if (primitive.indices is None and primitive.mode == 4 and count % 3 == 0
                and count < MAX_VERTICES):  # 4: GLTF.TRIANGLES
            primitive.indices = np.arange(count).reshape(-1, 3)


def install(pyrender) -> None:
    """Patch pyrender's `Primitive` (a reversed element buffer beside its own) and its
    renderer's forward pass (the two passes where they give the same pixels)."""
    from OpenGL import GL

    _keep_reversed_elements(pyrender.primitive.Primitive, GL)
    _two_pass_forward(pyrender.renderer.Renderer, pyrender, GL)


def _keep_reversed_elements(primitive_class, GL) -> None:
    add, remove = primitive_class._add_to_context, primitive_class._remove_from_context

    def add_with_reversed(self):
        add(self)
        if self.indices is None or self.mode != 4 or self.poses is not None:
            return
        triangles = np.asarray(self.indices).reshape(-1, 3)[::-1]
        buffer = GL.glGenBuffers(1)  # filled through ARRAY_BUFFER: no vertex array is bound
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, buffer)
        data = np.ascontiguousarray(triangles.astype(np.uint32)).ravel()
        GL.glBufferData(GL.GL_ARRAY_BUFFER, data.nbytes, data, GL.GL_STATIC_DRAW)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, 0)
        setattr(self, REVERSED, buffer)

    def remove_with_reversed(self):
        buffer = self.__dict__.pop(REVERSED, None)
        if buffer is not None and self._vaid is not None:
            GL.glDeleteBuffers(1, [buffer])
        remove(self)

    primitive_class._add_to_context = add_with_reversed
    primitive_class._remove_from_context = remove_with_reversed


def _covered(primitives) -> bool:
    """Whether two passes give a single pass's pixels for all of these primitives."""
    for primitive in primitives:
        material = primitive.material
        if (REVERSED not in primitive.__dict__ or material.is_transparent
                or material.wireframe):
            return False
    return True


def _two_pass_forward(renderer_class, pyrender, GL) -> None:
    forward_pass = renderer_class._forward_pass
    flags_type, program_flags = pyrender.constants.RenderFlags, pyrender.constants.ProgramFlags

    def forward(self, scene, flags, seg_node_map=None):
        nodes = [n for n in self._sorted_mesh_nodes(scene) if n.mesh.is_visible]
        pairs = [(n, p) for n in nodes for p in n.mesh.primitives]
        self.trustloc_passes = 1
        if (not getattr(self, "trustloc_prepass", True) or int(flags) & ~int(flags_type.OFFSCREEN)
                or not _covered(p for _, p in pairs)):
            return forward_pass(self, scene, flags, seg_node_map)
        self.trustloc_passes = 2
        self._configure_forward_pass_viewport(flags)
        GL.glClearColor(*scene.bg_color)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        GL.glEnable(GL.GL_MULTISAMPLE)
        V, P = self._get_camera_matrices(scene)
        depth_flags = (flags & flags_type.OFFSCREEN) | flags_type.DEPTH_ONLY
        GL.glColorMask(GL.GL_FALSE, GL.GL_FALSE, GL.GL_FALSE, GL.GL_FALSE)
        for node, primitive in pairs:
            program = self._get_primitive_program(primitive, depth_flags, program_flags.NONE)
            program._bind()
            program.set_uniform("V", V)
            program.set_uniform("P", P)
            _draw_depth(primitive, scene.get_pose(node), program, GL)
        GL.glColorMask(GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE)
        GL.glDepthMask(GL.GL_FALSE)
        GL.glDepthFunc(GL.GL_EQUAL)
        try:
            program = _lit_pass_reversed(self, scene, flags, pairs, V, P, program_flags, GL)
        finally:
            GL.glDepthMask(GL.GL_TRUE)
            GL.glDepthFunc(GL.GL_LESS)
        if program is not None:
            program._unbind()
        GL.glFlush()
        if flags & flags_type.OFFSCREEN:
            return self._read_main_framebuffer(scene, flags)
        return None

    renderer_class._forward_pass = forward


def _draw_depth(primitive, pose, program, GL) -> None:
    """One primitive into the depth buffer, culled as its lit draw will cull it."""
    program.set_uniform("M", pose)
    primitive._bind()
    GL.glPolygonMode(GL.GL_FRONT_AND_BACK, GL.GL_FILL)
    if primitive.material.doubleSided:
        GL.glDisable(GL.GL_CULL_FACE)
    else:
        GL.glEnable(GL.GL_CULL_FACE)
        GL.glCullFace(GL.GL_BACK)
    GL.glDrawElementsInstanced(primitive.mode, primitive.indices.size, GL.GL_UNSIGNED_INT,
                               ctypes.c_void_p(0), 1)
    primitive._unbind()


def _lit_pass_reversed(renderer, scene, flags, pairs, V, P, program_flags, GL):
    """pyrender's lit draw of each primitive, last first, each from its reversed element
    buffer (swapped into its vertex array for the draw, then put back)."""
    program = None
    camera_position = scene.get_pose(scene.main_camera_node)[:3, 3]
    for node, primitive in reversed(pairs):
        program = renderer._get_primitive_program(primitive, flags, program_flags.USE_MATERIAL)
        program._bind()
        program.set_uniform("V", V)
        program.set_uniform("P", P)
        program.set_uniform("cam_pos", camera_position)
        renderer._bind_lighting(scene, program, node, flags)
        GL.glBindVertexArray(primitive._vaid)
        GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, primitive.__dict__[REVERSED])
        try:
            renderer._bind_and_draw_primitive(primitive=primitive, pose=scene.get_pose(node),
                                              program=program, flags=flags)
        finally:
            GL.glBindVertexArray(primitive._vaid)
            GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, primitive._buffers[-1])
            GL.glBindVertexArray(0)
        renderer._reset_active_textures()
    return program
