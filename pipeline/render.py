"""The one headless renderer (moderngl, standalone EGL context, Mesa llvmpipe in CI).

Used by the simulator (range/RGB synthesis), reconstruction (texture renders, stage images)
and animation (expression images). It renders a triangle mesh through a pinhole camera given
by :class:`pipeline.geometry.Intrinsics` in the OpenCV-style camera frame of docs/frames.md
(+X right, +Y down, +Z forward, mm) and returns, per pixel:

- ``color``   uint8 (H, W, 3) RGB, lit (or plain albedo when ``lighting`` is None);
- ``albedo``  uint8 (H, W, 3) RGB, the unlit surface colour;
- ``depth_mm`` float32 (H, W): exact z of the visible surface along camera +Z, NaN background;
- ``tri_id``  int32 (H, W): index of the visible triangle in ``faces``, -1 background;
- ``normal``  float32 (H, W, 3): unit interpolated vertex normal in the camera frame, NaN background.

Pixel (u, v) of the result samples the scene at the pixel *centre* (u, v) of ``project_points``
(integer centres, docs/frames.md); no anti-aliasing is done, so every value belongs to exactly one
surface point. Depth comes from a float32 attachment holding the perspective-correct camera z,
not from the non-linear depth buffer.

One :class:`Renderer` keeps one GL context and its framebuffers for its lifetime; it may be called
from any thread (calls are serialised by a lock; the context is made current per call).
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import moderngl
import numpy as np
from numpy.typing import NDArray

from pipeline import geometry
from pipeline.geometry import Intrinsics

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

OUTPUTS = ("color", "albedo", "depth", "tri_id", "normal")
MAX_LIGHTS = 4

_VERTEX_SHADER = """
#version 330
uniform mat4 T_cam_from_mesh;
uniform vec4 proj_x;   // clip = (proj_x . p, proj_y . p, proj_z . p, z)
uniform vec4 proj_y;
uniform vec4 proj_z;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_pos;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_uv;
void main() {
    vec4 p = T_cam_from_mesh * vec4(in_pos, 1.0);
    v_pos = p.xyz;
    v_normal = mat3(T_cam_from_mesh) * in_normal;
    v_color = in_color;
    v_uv = in_uv;
    gl_Position = vec4(dot(proj_x, p), dot(proj_y, p), dot(proj_z, p), p.z);
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform bool use_texture;
uniform sampler2D tex;
uniform bool lit;
uniform float ambient;
uniform int n_lights;
uniform vec3 light_dir[4];       // camera frame, from the surface towards the light
uniform float light_intensity[4];
uniform float specular;
uniform float shininess;
in vec3 v_pos;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_uv;
layout(location = 0) out vec4 out_color;
layout(location = 1) out vec4 out_albedo;
layout(location = 2) out float out_z;
layout(location = 3) out vec4 out_normal;
layout(location = 4) out int out_tri;
void main() {
    vec3 albedo = use_texture ? texture(tex, v_uv).rgb : v_color;
    vec3 n = normalize(v_normal);
    vec3 shaded = albedo;
    if (lit) {
        vec3 view = normalize(-v_pos);
        vec3 nf = dot(n, view) < 0.0 ? -n : n;   // two-sided lighting
        float diffuse = ambient;
        float spec = 0.0;
        for (int i = 0; i < n_lights; ++i) {
            vec3 l = normalize(light_dir[i]);
            float ndl = max(dot(nf, l), 0.0);
            diffuse += light_intensity[i] * ndl;
            if (ndl > 0.0 && specular > 0.0) {
                vec3 h = normalize(l + view);
                spec += light_intensity[i] * specular * pow(max(dot(nf, h), 0.0), shininess);
            }
        }
        shaded = albedo * diffuse + vec3(spec);
    }
    out_color = vec4(clamp(shaded, 0.0, 1.0), 1.0);
    out_albedo = vec4(albedo, 1.0);
    out_z = v_pos.z;
    out_normal = vec4(n, 1.0);
    out_tri = gl_PrimitiveID + 1;   // 0 stays "background" after clearing
}
"""


@dataclass(frozen=True)
class Lighting:
    """Lambert + Blinn-Phong lighting with directional lights given in the camera frame.

    ``lights`` holds up to four (direction, intensity) pairs; a direction points from the surface
    towards the light (camera frame, need not be unit). The default is a head-light slightly above
    the camera, like a ring flash.
    """

    ambient: float = 0.25
    lights: tuple[tuple[tuple[float, float, float], float], ...] = (((0.0, -0.3, -1.0), 0.8),)
    specular: float = 0.0
    shininess: float = 20.0

    def __post_init__(self) -> None:
        if len(self.lights) > MAX_LIGHTS:
            raise ValueError(f"at most {MAX_LIGHTS} lights are supported, got {len(self.lights)}")


class RenderResult:
    """Per-pixel outputs of one render (see the module docstring); entries not requested are None.

    Outputs are decoded from the read-back buffers on first access; :meth:`sample` decodes only a
    sub-grid, which is much cheaper when a caller needs a few pixels of a large image.
    """

    def __init__(self, raw: dict[str, bytes], width: int, height: int, background: tuple[int, int, int],
                 requested: Sequence[str]) -> None:
        self._raw = raw                      # always holds "tri_id": the coverage mask of every output
        self._shape = (height, width)
        self._background = background
        self._requested = set(requested)
        self._cache: dict[str, NDArray[Any]] = {}

    def _decode(self, name: str, rows: slice, cols: slice) -> NDArray[Any]:
        h, w = self._shape
        tri = np.frombuffer(self._raw["tri_id"], np.int32).reshape(h, w)[rows, cols] - 1
        bg = tri < 0
        if name == "tri_id":
            return tri
        buf = self._raw[name]
        if name in ("color", "albedo"):
            c = np.frombuffer(buf, np.uint8).reshape(h, w, 4)[rows, cols, :3].copy()
            if name == "color" and self._background != (0, 0, 0):
                c[bg] = self._background
            return c
        if name == "depth":
            z = np.frombuffer(buf, np.float32).reshape(h, w)[rows, cols].copy()
            z[bg] = np.nan
            return z
        # Unit length from the shader, to half-float precision (~1e-3).
        n = np.frombuffer(buf, np.float16).reshape(h, w, 4)[rows, cols, :3].astype(np.float32)
        n[bg] = np.nan
        return n

    def _get(self, name: str) -> NDArray[Any] | None:
        if name not in self._requested:
            return None
        if name not in self._cache:
            self._cache[name] = self._decode(name, slice(None), slice(None))
        return self._cache[name]

    def sample(self, name: str, rows: slice = slice(None), cols: slice = slice(None)) -> NDArray[Any]:
        """Decode output ``name`` ("color", "albedo", "depth", "tri_id", "normal") at rows × cols only."""
        if name not in self._requested:
            raise ValueError(f"output {name!r} was not rendered; request it in outputs=")
        return self._decode(name, rows, cols)

    @property
    def color(self) -> NDArray[np.uint8] | None:
        return self._get("color")

    @property
    def albedo(self) -> NDArray[np.uint8] | None:
        return self._get("albedo")

    @property
    def depth_mm(self) -> F32 | None:
        return self._get("depth")

    @property
    def tri_id(self) -> NDArray[np.int32] | None:
        return self._get("tri_id")

    @property
    def normal(self) -> F32 | None:
        return self._get("normal")


@dataclass(eq=False)
class GpuMesh:
    """A mesh uploaded to one :class:`Renderer` (vertex data stays on the GPU between draws)."""

    n_vertices: int
    n_faces: int
    textured: bool
    _vao: moderngl.VertexArray
    _buffers: list[moderngl.Buffer] = field(default_factory=list)
    _texture: moderngl.Texture | None = None


def vertex_normals(vertices: NDArray[np.floating], faces: NDArray[np.integer]) -> F32:
    """pipeline.geometry.vertex_normals as float32, the form the GPU takes."""
    return geometry.vertex_normals(vertices, faces).astype(np.float32)


def projection_rows(K: Intrinsics, width: int, height: int, near_mm: float, far_mm: float) -> F32:
    """Rows (x, y, z) of the clip-space projection used by the renderer, (3, 4) float32.

    Window coordinate u_w = u + 0.5 for image coordinate u of ``project_points``, so pixel i (whose
    centre GL samples at i + 0.5) sees exactly the point that projects to u = i. No y flip: GL row 0
    is image row 0 (the readback is then already top-down).
    """
    a = (far_mm + near_mm) / (far_mm - near_mm)
    b = -2.0 * far_mm * near_mm / (far_mm - near_mm)
    return np.array([
        [2.0 * K.fx / width, 0.0, 2.0 * (K.cx + 0.5) / width - 1.0, 0.0],
        [0.0, 2.0 * K.fy / height, 2.0 * (K.cy + 0.5) / height - 1.0, 0.0],
        [0.0, 0.0, a, b],
    ], dtype=np.float32)


@functools.cache
def _gl_libraries() -> dict[str, str]:
    """libGL and libEGL as glcontext finds them, looked up once per process: glcontext otherwise
    runs ``ldconfig -p`` for each on every context it creates (≈ 5 ms apiece, ten per reprocess)."""
    from ctypes.util import find_library
    return {k: v for k, v in (("libgl", find_library("GL")), ("libegl", find_library("EGL"))) if v}


class Renderer:
    """Headless renderer of fixed image size ``width`` × ``height`` pixels.

    The GL context is created on first use and kept; framebuffers are reused between renders.
    """

    def __init__(self, width: int, height: int) -> None:
        if width <= 0 or height <= 0:
            raise ValueError(f"render size must be positive, got {width}x{height}")
        self.width = int(width)
        self.height = int(height)
        self._lock = threading.RLock()
        self._ctx: moderngl.Context | None = None
        self._prog: moderngl.Program | None = None
        self._fbo: moderngl.Framebuffer | None = None
        self._targets: dict[str, moderngl.Texture] = {}
        self._dummy_tex: moderngl.Texture | None = None

    # -- context -----------------------------------------------------------------------------
    def _context(self) -> moderngl.Context:
        if self._ctx is None:
            ctx = moderngl.create_standalone_context(backend="egl", **_gl_libraries())  # type: ignore[arg-type]
            # Release it from the creating thread so any thread can make it current per call.
            ctx.__exit__(None, None, None)
            with ctx:
                self._prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
                size = (self.width, self.height)
                self._targets = {
                    "color": ctx.texture(size, 4, dtype="f1"),
                    "albedo": ctx.texture(size, 4, dtype="f1"),
                    "depth": ctx.texture(size, 1, dtype="f4"),
                    "normal": ctx.texture(size, 4, dtype="f2"),
                    "tri_id": ctx.texture(size, 1, dtype="i4"),
                }
                order = ("color", "albedo", "depth", "normal", "tri_id")
                self._fbo = ctx.framebuffer(color_attachments=[self._targets[k] for k in order],
                                            depth_attachment=ctx.depth_renderbuffer(size))
                self._dummy_tex = ctx.texture((1, 1), 3, data=b"\xff\xff\xff")
            self._ctx = ctx
        return self._ctx

    def release(self) -> None:
        """Free the GL context and everything uploaded to it."""
        with self._lock:
            if self._ctx is not None:
                self._ctx.release()
                self._ctx = None

    # -- meshes ------------------------------------------------------------------------------
    def upload_mesh(self, vertices: NDArray[np.floating], faces: NDArray[np.integer], *,
                    colors: NDArray[np.floating] | None = None,
                    uv: NDArray[np.floating] | None = None,
                    texture: NDArray[np.uint8] | None = None,
                    normals: NDArray[np.floating] | None = None) -> GpuMesh:
        """Upload a mesh: vertices (N, 3) mm in the mesh's own frame, faces (M, 3) vertex indices.

        Colour is either per-vertex ``colors`` (N, 3) in [0, 1] or ``uv`` (N, 2) into ``texture``
        (H, W, 3) uint8 RGB, where uv (0, 0) is the top-left corner of the texture image's first
        row and (1, 1) the bottom-right corner. Without either the surface is white. ``normals``
        (N, 3) default to area-weighted vertex normals.
        """
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        f = np.ascontiguousarray(faces, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must be (N, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must be (M, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError("faces index vertices that do not exist")
        n = len(v)
        nrm = vertex_normals(v, f) if normals is None else np.ascontiguousarray(normals, dtype=np.float32)
        textured = uv is not None and texture is not None
        if uv is not None and texture is None:
            raise ValueError("uv given without a texture image")
        col = (np.ones((n, 3), np.float32) if colors is None
               else np.ascontiguousarray(colors, dtype=np.float32))
        tc = np.zeros((n, 2), np.float32) if uv is None else np.ascontiguousarray(uv, dtype=np.float32)
        for name, arr, width in (("normals", nrm, 3), ("colors", col, 3), ("uv", tc, 2)):
            if arr.shape != (n, width):
                raise ValueError(f"{name} must be ({n}, {width}), got {arr.shape}")
        with self._lock:
            ctx = self._context()
            with ctx:
                assert self._prog is not None
                bufs = [ctx.buffer(a.tobytes()) for a in (v, nrm, col, tc)]
                ibo = ctx.buffer(f.tobytes())
                vao = ctx.vertex_array(self._prog, [
                    (bufs[0], "3f", "in_pos"), (bufs[1], "3f", "in_normal"),
                    (bufs[2], "3f", "in_color"), (bufs[3], "2f", "in_uv"),
                ], index_buffer=ibo, index_element_size=4)
                tex = None
                if textured:
                    assert texture is not None
                    img = np.ascontiguousarray(texture, dtype=np.uint8)
                    if img.ndim != 3 or img.shape[2] != 3:
                        raise ValueError(f"texture must be (H, W, 3) uint8, got {img.shape}")
                    tex = ctx.texture((img.shape[1], img.shape[0]), 3, data=img.tobytes(), alignment=1)
                    tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
                    tex.repeat_x = tex.repeat_y = False
        return GpuMesh(n, len(f), textured, vao, [*bufs, ibo], tex)

    def update_vertices(self, mesh: GpuMesh, vertices: NDArray[np.floating],
                        normals: NDArray[np.floating] | None = None) -> None:
        """Replace the vertex positions (and normals) of an uploaded mesh of the same size."""
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        if v.shape != (mesh.n_vertices, 3):
            raise ValueError(f"vertices must be ({mesh.n_vertices}, 3), got {v.shape}")
        with self._lock, self._context():
            mesh._buffers[0].write(v.tobytes())
            if normals is not None:
                mesh._buffers[1].write(np.ascontiguousarray(normals, dtype=np.float32).tobytes())

    def free_mesh(self, mesh: GpuMesh) -> None:
        """Release the GPU resources of an uploaded mesh."""
        with self._lock:
            if self._ctx is None:
                return
            with self._ctx:
                mesh._vao.release()
                for b in mesh._buffers:
                    b.release()
                if mesh._texture is not None:
                    mesh._texture.release()

    # -- drawing -----------------------------------------------------------------------------
    def draw(self, mesh: GpuMesh, K: Intrinsics, *, T_cam_from_mesh: F64 | None = None,
             lighting: Lighting | None = None, near_mm: float = 50.0, far_mm: float = 10000.0,
             outputs: Sequence[str] = ("color", "depth", "tri_id"),
             background: tuple[int, int, int] = (0, 0, 0), cull_back_faces: bool = False) -> RenderResult:
        """Render an uploaded mesh seen by camera ``K`` (in this renderer's pixel units).

        T_cam_from_mesh: 4×4 rigid transform from the mesh frame to the camera frame (default
        identity: vertices are already camera-frame mm). Only the listed ``outputs`` are read back.
        cull_back_faces: skip triangles facing away from the camera (faces counter-clockwise seen
        from outside); faster for closed meshes, whose back faces are never the nearest surface.
        """
        unknown = set(outputs) - set(OUTPUTS)
        if unknown:
            raise ValueError(f"unknown render outputs {sorted(unknown)}; choose from {OUTPUTS}")
        if K.k1 != 0.0 or K.k2 != 0.0:
            raise ValueError("the renderer is a pure pinhole; undistort first (k1 = k2 = 0 required)")
        if not 0 < near_mm < far_mm:
            raise ValueError(f"need 0 < near < far, got near={near_mm} far={far_mm}")
        T = np.eye(4) if T_cam_from_mesh is None else np.asarray(T_cam_from_mesh, dtype=np.float64)
        rows = projection_rows(K, self.width, self.height, near_mm, far_mm)
        w, h = self.width, self.height
        with self._lock:
            ctx = self._context()
            with ctx:
                assert self._prog is not None and self._fbo is not None
                prog = self._prog
                prog["T_cam_from_mesh"].write(T.T.astype(np.float32).tobytes())  # type: ignore[union-attr]
                for name, row in zip(("proj_x", "proj_y", "proj_z"), rows, strict=True):
                    prog[name].value = tuple(float(x) for x in row)  # type: ignore[union-attr]
                prog["use_texture"].value = mesh.textured  # type: ignore[union-attr]
                light = lighting or Lighting()
                prog["lit"].value = lighting is not None  # type: ignore[union-attr]
                prog["ambient"].value = light.ambient  # type: ignore[union-attr]
                prog["n_lights"].value = len(light.lights)  # type: ignore[union-attr]
                dirs = [d for d, _ in light.lights] + [(0.0, 0.0, -1.0)] * (MAX_LIGHTS - len(light.lights))
                gains = [g for _, g in light.lights] + [0.0] * (MAX_LIGHTS - len(light.lights))
                prog["light_dir"].write(np.asarray(dirs, np.float32).tobytes())  # type: ignore[union-attr]
                prog["light_intensity"].write(np.asarray(gains, np.float32).tobytes())  # type: ignore[union-attr]
                prog["specular"].value = light.specular  # type: ignore[union-attr]
                prog["shininess"].value = light.shininess  # type: ignore[union-attr]
                (mesh._texture or self._dummy_tex).use(location=0)  # type: ignore[union-attr]
                prog["tex"].value = 0  # type: ignore[union-attr]
                self._fbo.use()
                ctx.viewport = (0, 0, w, h)
                self._fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                ctx.enable(moderngl.DEPTH_TEST)
                if cull_back_faces:
                    # The y-down projection mirrors the image, so outward CCW faces appear clockwise.
                    ctx.front_face = "cw"
                    ctx.enable(moderngl.CULL_FACE)
                else:
                    ctx.disable(moderngl.CULL_FACE)
                mesh._vao.render(moderngl.TRIANGLES)
                # tri_id is always read: it is the coverage mask for the other outputs.
                raw = {k: self._targets[k].read() for k in {*outputs, "tri_id"}}
        return RenderResult(raw, w, h, background, outputs)

    def render(self, vertices: NDArray[np.floating], faces: NDArray[np.integer], K: Intrinsics, *,
               T_cam_from_mesh: F64 | None = None,
               colors: NDArray[np.floating] | None = None,
               uv: NDArray[np.floating] | None = None,
               texture: NDArray[np.uint8] | None = None,
               normals: NDArray[np.floating] | None = None,
               lighting: Lighting | None = None, near_mm: float = 50.0, far_mm: float = 10000.0,
               outputs: Sequence[str] = ("color", "depth", "tri_id"),
               background: tuple[int, int, int] = (0, 0, 0), cull_back_faces: bool = False) -> RenderResult:
        """One-shot render: upload, draw, free. See :meth:`upload_mesh` and :meth:`draw`."""
        mesh = self.upload_mesh(vertices, faces, colors=colors, uv=uv, texture=texture, normals=normals)
        try:
            return self.draw(mesh, K, T_cam_from_mesh=T_cam_from_mesh, lighting=lighting,
                             near_mm=near_mm, far_mm=far_mm, outputs=outputs, background=background,
                             cull_back_faces=cull_back_faces)
        finally:
            self.free_mesh(mesh)
