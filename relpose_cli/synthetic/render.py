"""Headless OpenGL rasteriser (moderngl on EGL) for training renders with exact OpenCV cameras.

One GL context per process (created lazily). A `RenderObject` is a list of `Part`s: triangle
meshes with positions, normals and one material each (flat colour, vertex colours, a texture read
through the mesh UVs, or a texture projected in object space: cylindrical, triplanar, spherical).
`Renderer.render` takes an OpenCV camera (x_cam = R @ X + t, +X right, +Y down, +Z forward, pixel
(0, 0) is the top-left corner of the image, so the image centre is (W/2, H/2)) and returns RGB and
coverage alpha.

Projection: the vertex shader computes x_cam = R X + t and writes clip coordinates
(fx x + cx' z, fy y + cy' z, depth, z) scaled to NDC so that NDC (-1, -1) is pixel (0, 0). The GL
framebuffer's row 0 is read first by `fbo.read`, so rows come out top-to-bottom in OpenCV order
with no flip; flipping y relative to GL only mirrors the winding, and both faces are drawn.
Textures are ordinary images (row 0 on top) addressed OpenGL-style: v = 0 is the bottom row.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from relpose_cli.errors import RelposeError

# Material modes, shared with the fragment shader.
MODE_SOLID = 0
MODE_UV = 1
MODE_CYLINDRICAL = 2
MODE_TRIPLANAR = 3
MODE_SPHERICAL = 4

_VERTEX_SHADER = """
#version 330
uniform mat3 R;
uniform vec3 t;
uniform vec4 proj;      // 2fx/W, 2fy/H, 2cx/W - 1, 2cy/H - 1
uniform vec2 depth;     // (f+n)/(f-n), -2fn/(f-n)
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_color;
out vec3 v_obj;
out vec3 v_objn;
out vec3 v_cam;
out vec3 v_normal;
out vec2 v_uv;
out vec3 v_color;
void main() {
    vec3 xc = R * in_pos + t;
    v_obj = in_pos;
    v_objn = in_normal;
    v_cam = xc;
    v_normal = R * in_normal;
    v_uv = in_uv;
    v_color = in_color;
    gl_Position = vec4(proj.x * xc.x + proj.z * xc.z, proj.y * xc.y + proj.w * xc.z,
                       depth.x * xc.z + depth.y, xc.z);
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform int mode;
uniform bool use_vcolor;
uniform vec3 base_color;
uniform vec2 tex_scale;
uniform sampler2D tex;
uniform int n_lights;
uniform vec3 light_dir[3];   // camera frame, pointing from the surface to the light
uniform vec3 light_col[3];
uniform vec3 ambient;
uniform float spec_strength;
uniform float shininess;
in vec3 v_obj;
in vec3 v_objn;
in vec3 v_cam;
in vec3 v_normal;
in vec2 v_uv;
in vec3 v_color;
out vec4 f_color;
const float PI = 3.14159265;
void main() {
    vec3 albedo = base_color;
    if (use_vcolor) albedo *= v_color;
    if (mode == 1) {
        albedo *= texture(tex, v_uv).rgb;
    } else if (mode == 2) {
        vec2 uv = vec2(atan(v_obj.y, v_obj.x) / (2.0 * PI) + 0.5, v_obj.z * 0.5 + 0.5);
        albedo *= texture(tex, uv * tex_scale).rgb;
    } else if (mode == 3) {
        vec3 an = abs(v_objn);
        vec2 uv;
        if (an.x >= an.y && an.x >= an.z) uv = vec2(v_obj.y * sign(v_objn.x), v_obj.z);
        else if (an.y >= an.z) uv = vec2(-v_obj.x * sign(v_objn.y), v_obj.z);
        else uv = vec2(v_obj.x, v_obj.y * sign(v_objn.z));
        albedo *= texture(tex, (uv * 0.5 + 0.5) * tex_scale).rgb;
    } else if (mode == 4) {
        vec3 d = normalize(v_obj);
        vec2 uv = vec2(atan(d.y, d.x) / (2.0 * PI) + 0.5, 1.0 - acos(clamp(d.z, -1.0, 1.0)) / PI);
        albedo *= texture(tex, uv * tex_scale).rgb;
    }
    vec3 n = normalize(v_normal);
    vec3 view = normalize(-v_cam);
    if (dot(n, view) < 0.0) n = -n;
    vec3 col = ambient * albedo;
    for (int k = 0; k < n_lights; ++k) {
        float lam = max(dot(n, light_dir[k]), 0.0);
        vec3 h = normalize(light_dir[k] + view);
        float spec = pow(max(dot(n, h), 0.0), shininess) * step(0.0, lam);
        col += light_col[k] * (lam * albedo + spec_strength * spec);
    }
    f_color = vec4(clamp(col, 0.0, 1.0), 1.0);
}
"""


@dataclass
class Part:
    """One mesh with one material.

    positions (P, 3), normals (P, 3), faces (F, 3) int; uv (P, 2) for MODE_UV; colors (P, 3) in
    [0, 1] multiplied into the albedo when given; texture (H, W, 3) uint8 for the textured modes;
    tex_scale repeats the projected texture. Images have row 0 on top; uv has v = 0 at the bottom.
    """

    positions: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    mode: int = MODE_SOLID
    base_color: tuple[float, float, float] = (0.7, 0.7, 0.7)
    uv: np.ndarray | None = None
    colors: np.ndarray | None = None
    texture: np.ndarray | None = None
    tex_scale: tuple[float, float] = (1.0, 1.0)
    specular: float = 0.15
    shininess: float = 24.0


@dataclass
class RenderObject:
    """A renderable object: its parts, in a frame where the object fits the unit sphere at 0."""

    parts: list[Part]
    name: str = ""

    def vertices(self) -> np.ndarray:
        """All part positions stacked (P, 3)."""
        return np.concatenate([p.positions for p in self.parts], 0)


@dataclass
class Camera:
    """OpenCV pinhole camera: x_cam = R @ X + t; pixels (u, v) with (0, 0) the top-left corner."""

    R: np.ndarray
    t: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix (3, 3)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def project(self, X: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> pixel coordinates (N, 2)."""
        xc = X @ np.asarray(self.R).T + np.asarray(self.t)
        return np.stack(
            [self.fx * xc[:, 0] / xc[:, 2] + self.cx, self.fy * xc[:, 1] / xc[:, 2] + self.cy], 1
        )


@dataclass
class Lights:
    """Up to three directional lights in world coordinates (towards the light) plus ambient."""

    directions: np.ndarray  # (L, 3)
    colors: np.ndarray  # (L, 3)
    ambient: np.ndarray = field(default_factory=lambda: np.full(3, 0.3))

    @staticmethod
    def random(rng: np.random.Generator) -> Lights:
        """1-3 lights from random directions, mildly tinted, with random ambient."""
        n = int(rng.integers(1, 4))
        d = rng.normal(size=(n, 3))
        d[:, 2] = np.abs(d[:, 2]) + 0.3  # mostly from above
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        strength = rng.uniform(0.4, 0.9, size=(n, 1)) * np.array([[1.0]] + [[0.5]] * (n - 1))
        tint = 1.0 + rng.uniform(-0.12, 0.12, size=(n, 3))
        ambient = rng.uniform(0.25, 0.55) * (1.0 + rng.uniform(-0.08, 0.08, size=3))
        return Lights(d, strength * tint, ambient)


class _GpuObject:
    """Vertex arrays and textures of one RenderObject on the GPU."""

    def __init__(self, renderer: Renderer, obj: RenderObject) -> None:
        ctx = renderer.ctx
        self.items = []
        for part in obj.parts:
            n = len(part.positions)
            data = np.zeros((n, 11), np.float32)
            data[:, 0:3] = part.positions
            data[:, 3:6] = part.normals
            if part.uv is not None:
                data[:, 6:8] = part.uv
            data[:, 8:11] = 1.0 if part.colors is None else part.colors
            vbo = ctx.buffer(data.tobytes())
            ibo = ctx.buffer(np.ascontiguousarray(part.faces, dtype=np.int32).tobytes())
            vao = ctx.vertex_array(
                renderer.prog,
                [(vbo, "3f 3f 2f 3f", "in_pos", "in_normal", "in_uv", "in_color")],
                index_buffer=ibo,
                index_element_size=4,
            )
            tex = None
            if part.mode != MODE_SOLID and part.texture is not None:
                # row 0 of the image is the top; GL's t = 0 is the first row uploaded -> flip
                img = np.ascontiguousarray(part.texture[::-1, :, :3], dtype=np.uint8)
                tex = ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes())
                tex.build_mipmaps()
                tex.repeat_x = tex.repeat_y = True
            self.items.append((part, vao, vbo, ibo, tex))

    def release(self) -> None:
        """Free the GL objects."""
        for _, vao, vbo, ibo, tex in self.items:
            vao.release()
            vbo.release()
            ibo.release()
            if tex is not None:
                tex.release()
        self.items = []


class Renderer:
    """Offscreen rasteriser; reuse one per process (see `get_renderer`).

    MSAA (`samples`) triples the cost on llvmpipe, so the default is none: the training crops
    are downsampled from a larger frame (INTER_AREA), which antialiases for free.
    """

    def __init__(self, samples: int = 0) -> None:
        import moderngl

        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as e:  # noqa: BLE001 - any backend failure means no headless GL
            try:
                self.ctx = moderngl.create_standalone_context()
            except Exception:  # noqa: BLE001
                raise RelposeError(f"cannot create a headless OpenGL context: {e}") from None
        self.samples = min(samples, self.ctx.max_samples)
        self.prog = self.ctx.program(
            vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER
        )
        self._fbos: dict[tuple[int, int], tuple] = {}
        self._gpu: dict[int, tuple[RenderObject, _GpuObject]] = {}

    def _fbo(self, width: int, height: int) -> tuple:
        key = (width, height)
        if key not in self._fbos:
            ctx = self.ctx
            ms = ctx.framebuffer(
                color_attachments=[ctx.renderbuffer((width, height), 4, samples=self.samples)],
                depth_attachment=ctx.depth_renderbuffer((width, height), samples=self.samples),
            )
            out = ctx.framebuffer(color_attachments=[ctx.renderbuffer((width, height), 4)]) \
                if self.samples else ms
            if len(self._fbos) > 8:
                for a, b in self._fbos.values():
                    a.release()
                    if b is not a:
                        b.release()
                self._fbos.clear()
            self._fbos[key] = (ms, out)
        return self._fbos[key]

    def upload(self, obj: RenderObject) -> _GpuObject:
        """GPU copy of `obj`, cached by identity (a few objects at a time)."""
        key = id(obj)
        hit = self._gpu.get(key)
        if hit is not None and hit[0] is obj:
            return hit[1]
        if len(self._gpu) >= 8:
            for _, g in self._gpu.values():
                g.release()
            self._gpu.clear()
        g = _GpuObject(self, obj)
        self._gpu[key] = (obj, g)
        return g

    def render(
        self, obj: RenderObject, cam: Camera, lights: Lights, near: float = 0.05, far: float = 50.0,
        with_depth: bool = False,
    ) -> tuple[np.ndarray, ...]:
        """Rasterise `obj` -> RGB (H, W, 3) uint8 and coverage alpha (H, W) float32 in [0, 1].

        with_depth also returns the camera-frame depth z (H, W) float32 of each pixel centre's
        nearest surface (inf where no surface), read from the depth buffer (needs samples=0).
        """
        if with_depth and self.samples:
            raise RelposeError("depth read-back needs a renderer without MSAA (samples=0)")
        gpu = self.upload(obj)
        W, H = int(cam.width), int(cam.height)
        ms, out = self._fbo(W, H)
        ms.use()
        ctx = self.ctx
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        ms.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        R = np.asarray(cam.R, np.float64)
        prog = self.prog
        prog["R"].write(R.T.astype(np.float32).tobytes())  # GLSL matrices are column-major
        prog["t"].value = tuple(float(v) for v in cam.t)
        prog["proj"].value = (
            2 * cam.fx / W, 2 * cam.fy / H, 2 * cam.cx / W - 1, 2 * cam.cy / H - 1
        )
        prog["depth"].value = ((far + near) / (far - near), -2 * far * near / (far - near))
        n = min(len(lights.directions), 3)
        dirs = np.zeros((3, 3), np.float32)
        cols = np.zeros((3, 3), np.float32)
        dirs[:n] = lights.directions[:n] @ R.T
        cols[:n] = lights.colors[:n]
        prog["n_lights"].value = n
        prog["light_dir"].write(dirs.tobytes())
        prog["light_col"].write(cols.tobytes())
        prog["ambient"].value = tuple(float(v) for v in lights.ambient)
        for part, vao, _, _, tex in gpu.items:
            mode = part.mode if (tex is not None or part.mode == MODE_SOLID) else MODE_SOLID
            prog["mode"].value = mode
            prog["use_vcolor"].value = part.colors is not None
            prog["base_color"].value = tuple(float(c) for c in part.base_color)
            prog["tex_scale"].value = tuple(float(s) for s in part.tex_scale)
            prog["spec_strength"].value = float(part.specular)
            prog["shininess"].value = float(part.shininess)
            if tex is not None:
                tex.use(0)
                prog["tex"].value = 0
            vao.render()
        if out is not ms:
            ctx.copy_framebuffer(out, ms)
        buf = np.frombuffer(out.read(components=4), np.uint8).reshape(H, W, 4)
        rgb, alpha = buf[..., :3].copy(), buf[..., 3].astype(np.float32) / 255.0
        if not with_depth:
            return rgb, alpha
        d = np.frombuffer(ms.read(attachment=-1, components=1, dtype="f4"), np.float32)
        ndc = 2.0 * d.reshape(H, W).astype(np.float64) - 1.0  # = a + b / z, see `depth` above
        a, b = (far + near) / (far - near), -2 * far * near / (far - near)
        with np.errstate(divide="ignore"):
            z = np.where(d.reshape(H, W) < 1.0, b / (ndc - a), np.inf)
        return rgb, alpha, z.astype(np.float32)


_RENDERER: Renderer | None = None


def get_renderer() -> Renderer:
    """The process-wide renderer (one GL context per process)."""
    global _RENDERER
    if _RENDERER is None:
        _RENDERER = Renderer()
    return _RENDERER


def render(obj: RenderObject, cam: Camera, lights: Lights | None = None):
    """Convenience wrapper: render with the process renderer; default one light from the camera."""
    if lights is None:
        lights = Lights(-np.asarray(cam.R)[2:3] + 0.0, np.ones((1, 3)), np.full(3, 0.3))
    return get_renderer().render(obj, cam, lights)
