"""CPU renderer of the simulated worlds: open3d ray casting + numpy texture shading.

Camera
------
A pinhole camera with square pixels. The paper's robot camera has a 121.04 x 35.20 degree field
of view at 1920 x 1080, which is only possible with very non-square pixels (fx ~ 543 px,
fy ~ 1702 px). We keep the paper's *horizontal* FOV (``hfov_deg``, default 121.04) and derive the
vertical FOV from the image aspect ratio with square pixels::

    fx = fy = (width / 2) / tan(hfov / 2),   cx = width / 2,   cy = height / 2,
    vfov = 2 * atan((height / 2) / fy)       # 89.7 deg at 640 x 360, 105.9 deg at 320 x 240

so images are ordinary PINHOLE images that COLMAP and the matchers handle without special
cases. Pixel centres sit at integer + 0.5 (COLMAP's convention).

Pose convention (as in pycolmap): the camera pose is ``world_from_cam`` with the camera at
``(x_m, y_m, CAMERA_HEIGHT_M)`` looking horizontally along yaw (counter-clockwise from +x, z up);
camera axes are OpenCV's: x right, y down, z forward. ``cam_from_world`` is its inverse.

Shading
-------
Each ray's hit gives a triangle id and barycentric (u, v); the texture coordinate is the
barycentric blend of the triangle's three UVs (precomputed per triangle). The texel is read
bilinearly from a mip level chosen from the pixel footprint on the surface (so distant walls
do not alias into noise). Lighting: the hit point's room (from a 2D room-label raster) provides
a point light with colour, power and an ambient term; diffuse Lambert ``max(0, n . l)`` with an
inverse-square-like falloff ``1 / (1 + (d / 2.5 m)^2)``; no shadows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sim.worlds import World

__all__ = [
    "CAMERA_HEIGHT_M",
    "MESH_FILE",
    "TEXTURES_DIR",
    "Camera",
    "Mesh",
    "Renderer",
    "build_mesh",
    "load_renderer",
    "world_from_cam",
]

CAMERA_HEIGHT_M = 0.9  # camera height above the floor, m
_FALLOFF_M = 2.5  # light falloff distance, m
_MIP_LEVELS = 7  # 256, 128, ..., 4 px


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with square pixels (see the module docstring for the FOV treatment)."""

    width: int
    height: int
    hfov_deg: float = 121.04

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan((self.height / 2.0) / self.fy))

    def to_json(self) -> dict[str, Any]:
        """camera.json payload (PINHOLE: fx, fy, cx, cy in px)."""
        return {
            "model": "PINHOLE",
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "hfov_deg": self.hfov_deg,
            "vfov_deg": self.vfov_deg,
            "camera_height_m": CAMERA_HEIGHT_M,
            "paper_fov_deg": [121.04, 35.20],
            "fov_note": "horizontal FOV kept, vertical FOV from the aspect ratio with square pixels",
        }

    def directions(self) -> np.ndarray:
        """Unit ray directions in the camera frame (x right, y down, z forward): ``[H x W x 3]`` float32."""
        u = (np.arange(self.width, dtype=np.float64) + 0.5 - self.cx) / self.fx
        v = (np.arange(self.height, dtype=np.float64) + 0.5 - self.cy) / self.fy
        uu, vv = np.meshgrid(u, v)
        d = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d.astype(np.float32)


def world_from_cam(x_m: float, y_m: float, yaw_rad: float, z_m: float = CAMERA_HEIGHT_M) -> np.ndarray:
    """4x4 ``world_from_cam`` of a horizontal camera at (x, y, z) looking along ``yaw_rad``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    fwd = np.array([c, s, 0.0])
    right = np.array([s, -c, 0.0])  # fwd x z_up
    down = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = right, down, fwd
    T[:3, 3] = (x_m, y_m, z_m)
    return T


@dataclass
class Mesh:
    """Triangle soup of a world.

    Attributes:
        vertices: ``[V x 3]`` float32, m (world frame).
        triangles: ``[T x 3]`` int32 vertex indices.
        uvs: ``[T x 3 x 2]`` float32 texture coordinates of each triangle corner (1 = one repeat).
        tex_ids: ``[T]`` int32 texture index per triangle.
        normals: ``[T x 3]`` float32 unit face normals (outward from the box).
        uv_per_m: ``[T]`` float32 texture repeats per metre (mip level selection).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    uvs: np.ndarray
    tex_ids: np.ndarray
    normals: np.ndarray
    uv_per_m: np.ndarray

    def save(self, path: str | Path) -> None:
        """Write the mesh as a compressed .npz (plain arrays, no pickles)."""
        np.savez_compressed(
            path,
            vertices=self.vertices,
            triangles=self.triangles,
            uvs=self.uvs,
            tex_ids=self.tex_ids,
            normals=self.normals,
            uv_per_m=self.uv_per_m,
        )

    @classmethod
    def load(cls, path: str | Path) -> Mesh:
        with np.load(path, allow_pickle=False) as z:
            return cls(**{k: z[k] for k in ("vertices", "triangles", "uvs", "tex_ids", "normals", "uv_per_m")})


# right vector (u axis) of each face as seen from the front, and its outward normal
_FACE_AXES = {
    0: (np.array([0.0, -1.0, 0.0]), np.array([-1.0, 0.0, 0.0])),
    1: (np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])),
    2: (np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])),
    3: (np.array([-1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])),
    4: (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])),
    5: (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])),
}


def _face_corners(lo: np.ndarray, hi: np.ndarray, f: int) -> np.ndarray:
    """The 4 corners ``[4 x 3]`` of face ``f`` of the box ``lo..hi`` (in quad order)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    if f in (0, 1):
        x = x0 if f == 0 else x1
        return np.array([[x, y0, z0], [x, y1, z0], [x, y1, z1], [x, y0, z1]])
    if f in (2, 3):
        y = y0 if f == 2 else y1
        return np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]])
    z = z0 if f == 4 else z1
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])


def build_mesh(world: World) -> Mesh:
    """Triangulate every box of ``world`` (2 triangles per visible face) with per-corner UVs."""
    verts: list[np.ndarray] = []
    uvs: list[np.ndarray] = []
    tex: list[int] = []
    normals: list[np.ndarray] = []
    upm: list[float] = []
    for box in world.boxes:
        lo, hi = np.array(box.lo), np.array(box.hi)
        for f in range(6):
            if box.kind == "floor" and f != 5:
                continue
            if box.kind == "ceiling" and f != 4:
                continue
            if f == 4 and lo[2] <= 1e-6:
                continue  # bottom faces on the floor are never seen
            corners = _face_corners(lo, hi, f)
            right, normal = _FACE_AXES[f]
            if f in (4, 5):
                uv = corners[:, :2] / box.uv_m
                scale = 1.0 / box.uv_m
            elif f == box.picture_face:
                u = corners @ right
                w = max(u.max() - u.min(), 1e-6)
                hgt = max(hi[2] - lo[2], 1e-6)
                uv = np.stack([(u - u.min()) / w, (hi[2] - corners[:, 2]) / hgt], axis=1)
                uv = 0.004 + 0.992 * uv
                scale = 1.0 / max(w, hgt)
            else:
                uv = np.stack([corners @ right, -corners[:, 2]], axis=1) / box.uv_m
                scale = 1.0 / box.uv_m
            for tri in ((0, 1, 2), (0, 2, 3)):
                verts.append(corners[list(tri)])
                uvs.append(uv[list(tri)])
                tex.append(box.tex[f])
                normals.append(normal)
                upm.append(scale)
    T = len(verts)
    vertices = np.concatenate(verts).astype(np.float32)
    return Mesh(
        vertices=vertices,
        triangles=np.arange(3 * T, dtype=np.int32).reshape(T, 3),
        uvs=np.stack(uvs).astype(np.float32),
        tex_ids=np.asarray(tex, np.int32),
        normals=np.stack(normals).astype(np.float32),
        uv_per_m=np.asarray(upm, np.float32),
    )


class Renderer:
    """Render RGB views and depth of a world mesh.

    Args:
        mesh: the world's :class:`Mesh`.
        textures: list of ``[S x S x 3]`` uint8 textures indexed by ``mesh.tex_ids`` (same S).
        rooms: list of room dicts as in world.json (``rect_m``, ``light_xyz_m``, ``light_rgb``,
            ``light_power``, ``ambient``).
        camera: the :class:`Camera`.
    """

    def __init__(self, mesh: Mesh, textures: list[np.ndarray], rooms: list[dict[str, Any]], camera: Camera) -> None:
        import open3d as o3d

        from pipeline.sim.textures import mip_levels

        self.mesh = mesh
        self.camera = camera
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
        )
        self._o3d = o3d
        pyramids = [mip_levels(t, _MIP_LEVELS) for t in textures]
        n_levels = len(pyramids[0])
        # all mip levels of all textures in one flat texel array; per level: offset and side
        chunks, offsets, sides, off = [], [], [], 0
        for lv in range(n_levels):
            stack = np.stack([p[lv] for p in pyramids]).astype(np.uint8)
            chunks.append(stack.reshape(-1, 3))
            offsets.append(off)
            sides.append(stack.shape[1])
            off += stack.shape[0] * stack.shape[1] * stack.shape[2]
        self._texels = np.concatenate(chunks)
        self._lv_offset = np.asarray(offsets, np.int64)
        self._lv_side = np.asarray(sides, np.int64)
        self._n_levels = n_levels
        self.tex_size = textures[0].shape[0]
        self._dirs_cam = camera.directions().reshape(-1, 3)
        # room of every triangle (for its light): look up the face centre pushed 5 cm off the face
        rects = np.array([r["rect_m"] for r in rooms], np.float64)
        centre = mesh.vertices[mesh.triangles].mean(axis=1) + 0.05 * mesh.normals
        tri_room = np.zeros(len(centre), np.int64)
        best = np.full(len(centre), np.inf)
        for i, (x0, y0, x1, y1) in enumerate(rects):
            dx = np.maximum(np.maximum(x0 - centre[:, 0], centre[:, 0] - x1), 0.0)
            dy = np.maximum(np.maximum(y0 - centre[:, 1], centre[:, 1] - y1), 0.0)
            dd = dx * dx + dy * dy
            better = dd < best - 1e-12
            tri_room[better] = i
            best[better] = dd[better]
        # one per-triangle table, one gather per frame:
        # uv0 (2), uv1-uv0 (2), uv2-uv0 (2), normal (3), uv_per_m (1), tex id (1), room (1)
        uv = mesh.uvs.astype(np.float64)
        self._tri = np.concatenate(
            [
                uv[:, 0],
                uv[:, 1] - uv[:, 0],
                uv[:, 2] - uv[:, 0],
                mesh.normals.astype(np.float64),
                mesh.uv_per_m[:, None].astype(np.float64),
                mesh.tex_ids[:, None].astype(np.float64),
                tri_room[:, None].astype(np.float64),
            ],
            axis=1,
        ).astype(np.float32)
        self._light_pos = np.array([r["light_xyz_m"] for r in rooms], np.float32)
        self._light_rgb = np.array([r["light_rgb"] for r in rooms], np.float32)
        self._light_pow = np.array([r["light_power"] for r in rooms], np.float32)
        self._ambient = np.array([r["ambient"] for r in rooms], np.float32)

    def _rays(self, x_m: float, y_m: float, yaw_rad: float, z_m: float) -> tuple[np.ndarray, np.ndarray]:
        T = world_from_cam(x_m, y_m, yaw_rad, z_m)
        d = (self._dirs_cam @ T[:3, :3].T.astype(np.float32)).astype(np.float32)
        o = np.broadcast_to(T[:3, 3].astype(np.float32), d.shape)
        return np.ascontiguousarray(np.concatenate([o, d], axis=1)), d

    def cast(self, x_m: float, y_m: float, yaw_rad: float, z_m: float = CAMERA_HEIGHT_M) -> dict[str, np.ndarray]:
        """Raw ray casting: ``t_hit [H x W]`` (m along unit rays, inf = miss), ``primitive_ids``, ``uv``."""
        rays, _ = self._rays(x_m, y_m, yaw_rad, z_m)
        out = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        H, W = self.camera.height, self.camera.width
        return {
            "t_hit": out["t_hit"].numpy().reshape(H, W),
            "primitive_ids": out["primitive_ids"].numpy().reshape(H, W),
            "uv": out["primitive_uvs"].numpy().reshape(H, W, 2),
        }

    def depth(self, x_m: float, y_m: float, yaw_rad: float, z_m: float = CAMERA_HEIGHT_M) -> np.ndarray:
        """Distance along each pixel's ray to the first surface, m: ``[H x W]`` float32."""
        return self.cast(x_m, y_m, yaw_rad, z_m)["t_hit"]

    def render(self, x_m: float, y_m: float, yaw_rad: float, z_m: float = CAMERA_HEIGHT_M) -> np.ndarray:
        """RGB view from pose (x, y, yaw): ``[H x W x 3]`` uint8."""
        rays, d = self._rays(x_m, y_m, yaw_rad, z_m)
        out = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy()
        bary = out["primitive_uvs"].numpy()
        hit = np.isfinite(t)
        prim = np.where(hit, prim, 0).astype(np.int64)
        t = np.where(hit, t, 0.0).astype(np.float32)
        a = self._tri[prim]  # [N x 12]
        # texture coordinates from barycentrics: p = (1-u-v) P0 + u P1 + v P2
        bu, bv = bary[:, 0:1], bary[:, 1:2]
        uv = a[:, 0:2] + bu * a[:, 2:4] + bv * a[:, 4:6]
        n = a[:, 6:9]
        cos = np.einsum("ij,ij->i", n, d)
        n = n * -np.sign(cos + 1e-12)[:, None]
        # mip level from the pixel footprint (texels per pixel)
        footprint = t * (self.tex_size / self.camera.fx) / np.maximum(np.abs(cos), 0.25) * a[:, 9]
        level = np.clip(np.rint(np.log2(np.maximum(footprint, 1.0))), 0, self._n_levels - 1).astype(np.int64)
        tex = a[:, 10].astype(np.int64)
        room = a[:, 11].astype(np.int64)
        albedo = _bilinear(self._texels, self._lv_offset[level], self._lv_side[level], tex, uv)
        # lighting
        p = rays[:, :3] + d * t[:, None]
        L = self._light_pos[room] - p
        dist = np.sqrt(np.einsum("ij,ij->i", L, L)) + 1e-6
        lam = np.maximum(np.einsum("ij,ij->i", n, L) / dist, 0.0)
        fall = 1.0 / (1.0 + (dist * (1.0 / _FALLOFF_M)) ** 2)
        shade = self._ambient[room] + self._light_pow[room] * (0.35 + 1.1 * lam) * fall
        rgb = albedo * (shade[:, None] * self._light_rgb[room])
        rgb[~hit] = 0.0
        H, W = self.camera.height, self.camera.width
        return np.clip(rgb + 0.5, 0, 255).astype(np.uint8).reshape(H, W, 3)


def _bilinear(texels: np.ndarray, offset: np.ndarray, side: np.ndarray, tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Wrapped bilinear lookup.

    Args:
        texels: ``[M x 3]`` uint8, every mip level of every texture, flattened.
        offset: ``[N]`` start of the pixel's mip level in ``texels``.
        side: ``[N]`` side S of that level (texture t of the level starts at offset + t * S * S).
        tex: ``[N]`` texture ids; uv: ``[N x 2]`` texture coordinates (1 = one repeat).

    Returns:
        ``[N x 3]`` float32 colours.
    """
    sf = side.astype(np.float32)
    s = uv[:, 0] * sf - 0.5
    r = uv[:, 1] * sf - 0.5
    s0 = np.floor(s)
    r0 = np.floor(r)
    fs = (s - s0)[:, None]
    fr = (r - r0)[:, None]
    s0 = s0.astype(np.int64) % side
    r0 = r0.astype(np.int64) % side
    s1 = (s0 + 1) % side
    r1 = (r0 + 1) % side
    base = offset + tex * side * side
    row0 = base + r0 * side
    row1 = base + r1 * side
    c00 = texels[row0 + s0].astype(np.float32)
    c01 = texels[row0 + s1].astype(np.float32)
    c10 = texels[row1 + s0].astype(np.float32)
    c11 = texels[row1 + s1].astype(np.float32)
    top = c00 + (c01 - c00) * fs
    bot = c10 + (c11 - c10) * fs
    return top + (bot - top) * fr


MESH_FILE = "world_mesh.npz"  # mesh file name inside a dataset directory
TEXTURES_DIR = "textures"  # texture PNGs inside a dataset directory


def load_renderer(root: str | Path, width: int | None = None, height: int | None = None) -> Renderer:
    """Rebuild the renderer of a written dataset from its files (world.json, camera.json,
    world_mesh.npz, textures/*.png); ``width``/``height`` override the dataset's image size."""
    import cv2

    from pipeline.artifacts import read_json
    from pipeline.errors import UserError

    root = Path(root)
    world = read_json(root / "world.json")
    cam = read_json(root / "camera.json")
    mesh_path = root / MESH_FILE
    if not mesh_path.is_file():
        raise UserError(mesh_path, "missing: not a simulated dataset (or written by an older version)")
    textures = []
    for t in world["textures"]:
        p = root / TEXTURES_DIR / f"{t['name']}.png"
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise UserError(p, "texture missing or unreadable")
        textures.append(np.ascontiguousarray(img[..., ::-1]))
    camera = Camera(int(width or cam["width"]), int(height or cam["height"]), float(cam["hfov_deg"]))
    return Renderer(Mesh.load(mesh_path), textures, world["rooms"], camera)
