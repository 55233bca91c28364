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

Surface wear (``surface_detail`` > 0, worlds of generator ``sim-2`` on): the albedo is multiplied
by ``1 + surface_detail * g(p)``, where ``g`` is a non-periodic value noise in [-1, 1] of the hit
point's *world* position ``p`` (two octaves, 0.1 m and 0.4 m lattice cells, a hashed lattice, so
nothing repeats). The textures still tile every ``uv_m`` metres, but two stretches of the same
wallpaper now differ in their stains and shading, as two stretches of a real wall do; without it a
camera shifted by one texture period sees the same picture, and the matcher's RANSAC accepts the
shifted copy (the false edges measured in reports/paper-sim1). The fine octave fades out as a pixel's
footprint grows from a quarter to half a cell, so distant walls do not turn into pixel noise.

Implementation: the mip levels of all textures live in one uint8 atlas of wrap-padded tiles and
the bilinear read is a single ``cv2.remap`` (fixed-point weights, 1/32 texel), the per-triangle
data is one ``[rows x T]`` table gathered once per frame, and the light vectors are expanded
per triangle (``q = light - origin``, so ``L = q - t d`` per pixel); all float32. Measured
against the former per-pixel numpy evaluation (4 fancy-index gathers per pixel): 82 % of the
pixels identical, nearly all others +-1 grey level, PSNR ~46 dB; the only larger differences are
on coincident (coplanar, overlapping) faces of the world, whose z-fighting speckle depends on the
last bit of the ray directions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sim.worlds import World, nearest_rect

__all__ = [
    "CAMERA_HEIGHT_M",
    "MESH_FILE",
    "TEXTURES_DIR",
    "Camera",
    "Mesh",
    "Renderer",
    "build_mesh",
    "load_renderer",
    "surface_detail_of",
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

    Speed: everything that does not depend on the pose is precomputed once (camera-frame ray
    directions and work buffers, one per-triangle table, a padded texture atlas of every mip level),
    so a frame is one ray cast (open3d, all cores), one gather of the per-triangle table, a few
    float32 array operations and one ``cv2.remap`` (bilinear texel reads from the atlas). The
    buffers are reused between calls, so one renderer must not be shared between threads.
    """

    def __init__(
        self,
        mesh: Mesh,
        textures: list[np.ndarray],
        rooms: list[dict[str, Any]],
        camera: Camera,
        surface_detail: float = 0.0,
        detail_seed: int = 0,
    ) -> None:
        import open3d as o3d

        from pipeline.sim.textures import mip_levels

        self.mesh = mesh
        self.camera = camera
        self.surface_detail = float(surface_detail)
        self._detail_table = (
            np.random.default_rng([detail_seed, 9127]).uniform(-1.0, 1.0, _DETAIL_TABLE).astype(np.float32)
        )
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
        )
        self._o3d = o3d
        pyramids = [mip_levels(t, _MIP_LEVELS) for t in textures]
        n_levels = len(pyramids[0])
        self._n_levels = n_levels
        self.tex_size = textures[0].shape[0]
        # texture atlas: every level of every texture as a wrap-padded tile; key = tex * n_levels + level
        self._atlas, origin, side = _pack_atlas(pyramids)
        self._key_x0 = origin[:, 0].astype(np.float32)
        self._key_y0 = origin[:, 1].astype(np.float32)
        self._key_side = side.astype(np.float32)
        self._key_inv_side = (1.0 / side).astype(np.float32)
        # camera-frame unit ray directions, one contiguous row per axis: [3 x N]
        self._dirs_cam = np.ascontiguousarray(camera.directions().reshape(-1, 3).T)
        n_pix = self._dirs_cam.shape[1]
        self._dirs = np.empty((3, n_pix), np.float32)  # world-frame directions of the last pose, [3 x N]
        self._orig = np.empty((3, n_pix), np.float32)  # ray origins, [3 x N]
        self._tmp = np.empty(n_pix, np.float32)
        # room of every triangle (for its light): look up the face centre pushed 5 cm off the face
        rects = np.array([r["rect_m"] for r in rooms], np.float64)
        centre = mesh.vertices[mesh.triangles].mean(axis=1) + 0.05 * mesh.normals
        tri_room = nearest_rect(rects, centre[:, :2])
        self._tri_room = tri_room
        light_pos = np.array([r["light_xyz_m"] for r in rooms], np.float32)
        light_rgb = np.array([r["light_rgb"] for r in rooms], np.float32)
        light_pow = np.array([r["light_power"] for r in rooms], np.float32)
        ambient = np.array([r["ambient"] for r in rooms], np.float32)
        self._light_pos = light_pos
        # one per-triangle table [_ROWS x (T + 1)], gathered once per frame with the hit triangle ids;
        # column T is the "miss" column (all zero: black, no light). Rows: see the _R_* constants.
        n_tri = len(mesh.triangles)
        self._n_tri = n_tri
        tab = np.zeros((_ROWS, n_tri + 1), np.float32)
        uv = mesh.uvs.astype(np.float32)
        tab[_R_UV0 : _R_UV0 + 2, :n_tri] = uv[:, 0].T
        tab[_R_DUV1 : _R_DUV1 + 2, :n_tri] = (uv[:, 1] - uv[:, 0]).T
        tab[_R_DUV2 : _R_DUV2 + 2, :n_tri] = (uv[:, 2] - uv[:, 0]).T
        tab[_R_N : _R_N + 3, :n_tri] = mesh.normals.astype(np.float32).T
        # texels per pixel per metre of ray length (mip level selection)
        tab[_R_FOOT, :n_tri] = mesh.uv_per_m.astype(np.float32) * np.float32(self.tex_size / camera.fx)
        tab[_R_KEY, :n_tri] = mesh.tex_ids.astype(np.float32) * n_levels
        tab[_R_AMB, :n_tri] = ambient[tri_room]
        tab[_R_POW, :n_tri] = light_pow[tri_room]
        self._tab = tab
        self._tri_rgb = np.zeros((n_tri + 1, 3), np.float32)  # light colour per triangle, [T + 1 x 3]
        self._tri_rgb[:n_tri] = light_rgb[tri_room]

    def _rays(self, x_m: float, y_m: float, yaw_rad: float, z_m: float) -> np.ndarray:
        """Rays of a pose, ``[N x 6]`` float32 (origin, unit direction); leaves world directions in ``_dirs``."""
        import cv2

        T = world_from_cam(x_m, y_m, yaw_rad, z_m)
        R = T[:3, :3].astype(np.float32)
        dc, dw, tmp, orig = self._dirs_cam, self._dirs, self._tmp, self._orig
        for i in range(3):  # world direction i = sum_j R[i, j] * camera direction j (element-wise, no BLAS threads)
            np.multiply(dc[0], R[i, 0], out=dw[i])
            for j in (1, 2):
                if R[i, j] != 0.0:
                    np.multiply(dc[j], R[i, j], out=tmp)
                    np.add(dw[i], tmp, out=dw[i])
            orig[i].fill(np.float32(T[i, 3]))
        # interleave the six planes (much faster than strided column writes)
        return cv2.merge([orig[0], orig[1], orig[2], dw[0], dw[1], dw[2]]).reshape(-1, 6)

    def cast(self, x_m: float, y_m: float, yaw_rad: float, z_m: float = CAMERA_HEIGHT_M) -> dict[str, np.ndarray]:
        """Raw ray casting: ``t_hit [H x W]`` (m along unit rays, inf = miss), ``primitive_ids``, ``uv``."""
        rays = self._rays(x_m, y_m, yaw_rad, z_m)
        out = self.scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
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
        """RGB view from pose (x, y, yaw): ``[H x W x 3]`` uint8 (a new array every call)."""
        import cv2

        H, W = self.camera.height, self.camera.width
        rays = self._rays(x_m, y_m, yaw_rad, z_m)
        out = self.scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        t = out["t_hit"].numpy()  # [N], inf = miss
        prim = out["primitive_ids"].numpy()  # [N] uint32, INVALID_ID = miss
        bary = out["primitive_uvs"].numpy()  # [N x 2]
        n_tri = self._n_tri
        idx = np.minimum(prim, n_tri).astype(np.intp)  # misses -> the zero column
        t[idx == n_tri] = 0.0
        # per-frame light vectors from the camera: q = light - origin, |q|^2, n . q (per triangle)
        tab = self._tab
        q = self._light_pos[self._tri_room] - rays[0, :3]
        tab[_R_Q : _R_Q + 3, :n_tri] = q.T
        tab[_R_QQ, :n_tri] = np.einsum("ij,ij->i", q, q)
        tab[_R_NQ, :n_tri] = np.einsum("ij,ji->i", q, tab[_R_N : _R_N + 3, :n_tri])
        a = np.take(tab, idx, axis=1)  # [_ROWS x N]
        dx, dy, dz = self._dirs
        bu, bv = bary[:, 0], bary[:, 1]
        # texture coordinates from barycentrics: p = (1-u-v) P0 + u P1 + v P2
        u = a[_R_UV0] + bu * a[_R_DUV1] + bv * a[_R_DUV2]
        v = a[_R_UV0 + 1] + bu * a[_R_DUV1 + 1] + bv * a[_R_DUV2 + 1]
        cos = a[_R_N] * dx + a[_R_N + 1] * dy + a[_R_N + 2] * dz  # n . d
        # mip level from the pixel footprint (texels per pixel)
        foot = t * a[_R_FOOT] / np.maximum(np.abs(cos), np.float32(0.25))
        level = np.log2(np.maximum(foot, np.float32(1.0)))
        np.rint(level, out=level)
        np.minimum(level, np.float32(self._n_levels - 1), out=level)
        key = (a[_R_KEY] + level).astype(np.intp)
        side = self._key_side[key]
        inv_side = self._key_inv_side[key]
        mx = _wrap(u, side, inv_side) + self._key_x0[key]
        my = _wrap(v, side, inv_side) + self._key_y0[key]
        albedo = cv2.remap(
            self._atlas, mx.reshape(H, W), my.reshape(H, W), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        # lighting: L = q - t d (hit point to light), normal flipped towards the camera
        qd = a[_R_Q] * dx + a[_R_Q + 1] * dy + a[_R_Q + 2] * dz
        dist2 = a[_R_QQ] - t * (2.0 * qd - t)
        np.maximum(dist2, 0.0, out=dist2)
        dist = np.sqrt(dist2) + np.float32(1e-6)
        nl = t * cos - a[_R_NQ]  # (-n) . L
        nl = np.where(cos < 0, -nl, nl)
        lam = np.maximum(nl / dist, 0.0)
        fall = 1.0 / (1.0 + dist2 * np.float32(1.0 / _FALLOFF_M**2))
        shade = a[_R_AMB] + a[_R_POW] * (0.35 + 1.1 * lam) * fall
        if self.surface_detail > 0.0:
            # world position of each hit: origin + t * d (the origin is the same for every ray)
            o = rays[0, :3]
            pts = [o[i] + t * self._dirs[i] for i in range(3)]
            shade *= 1.0 + np.float32(self.surface_detail) * self._wear(pts, t)
        factor = np.take(self._tri_rgb, idx, axis=0)  # [N x 3], zero for misses
        factor *= shade[:, None]
        # albedo x light, rounded and saturated to uint8 in one pass
        return cv2.multiply(albedo, factor.reshape(H, W, 3), dtype=cv2.CV_8U)

    def _wear(self, pts: list[np.ndarray], t: np.ndarray) -> np.ndarray:
        """Non-periodic surface wear ``g(p)`` in [-1, 1] at world points ``pts`` (3 arrays ``[N]``): ``[N]``."""
        foot = t * np.float32(1.0 / self.camera.fx)  # metres covered by one pixel at the hit
        fine = _value_noise3(self._detail_table, pts, _DETAIL_CELLS_M[0])
        coarse = _value_noise3(self._detail_table, pts, _DETAIL_CELLS_M[1], salt=1)
        # band limit: the fine octave fades out between 1/4 and 1/2 cell per pixel
        w = np.clip(2.0 - foot * np.float32(4.0 / _DETAIL_CELLS_M[0]), 0.0, 1.0)
        return 0.6 * w * fine + 0.4 * coarse


_DETAIL_TABLE = 1 << 16  # random values of the wear's hashed lattice
_DETAIL_CELLS_M = (0.1, 0.4)  # lattice cells of the wear's two octaves, m
_HASH_MULTIPLIERS = tuple(np.int64(m) for m in (73856093, 19349663, 83492791))  # x, y, z lattice hash


def _value_noise3(table: np.ndarray, pts: list[np.ndarray], cell_m: float, salt: int = 0) -> np.ndarray:
    """Trilinear value noise on a hashed integer lattice of ``cell_m`` cells: ``[N]`` float32 in [-1, 1].

    The lattice value at integer point (i, j, k) is ``table[hash(i, j, k, salt)]``; the hash mixes
    the three coordinates with large odd multipliers, so the pattern has no period at world scale.
    """
    mask = np.int64(len(table) - 1)
    salt_h = np.int64(salt * 2654435761)
    hashed, weight = [], []  # per axis: the two corners' hash terms and trilinear weights
    for c, mult in zip(pts, _HASH_MULTIPLIERS, strict=True):
        s = c.astype(np.float64) / cell_m
        f = np.floor(s)
        i = f.astype(np.int64)
        hashed.append((i * mult, (i + 1) * mult))
        u = (s - f).astype(np.float32)
        u = u * u * (3.0 - 2.0 * u)  # smoothstep: no creases at the cell borders
        weight.append((1.0 - u, u))
    out = np.zeros(len(pts[0]), np.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            hxy = hashed[0][dx] ^ hashed[1][dy]
            wxy = weight[0][dx] * weight[1][dy]
            for dz in (0, 1):
                h = hxy ^ hashed[2][dz] ^ salt_h
                h ^= h >> np.int64(13)
                out += wxy * weight[2][dz] * table[h & mask]
    return out


# rows of the per-triangle table
_R_UV0, _R_DUV1, _R_DUV2 = 0, 2, 4  # uv of corner 0, uv1 - uv0, uv2 - uv0 (2 rows each)
_R_N = 6  # face normal (3 rows)
_R_FOOT = 9  # uv_per_m * tex_size / fx
_R_KEY = 10  # texture id * n_levels (atlas key of level 0)
_R_AMB, _R_POW = 11, 12  # the room light's ambient term and power
_R_Q = 13  # light position - camera origin (3 rows, per frame)
_R_QQ = 16  # |q|^2 (per frame)
_R_NQ = 17  # n . q (per frame)
_ROWS = 18


def _wrap(u: np.ndarray, side: np.ndarray, inv_side: np.ndarray) -> np.ndarray:
    """Texel coordinate of texture coordinate ``u`` (1 = one repeat) wrapped into ``[0, side]``: ``[N]`` float32.

    Texel centres sit at integer + 0.5 (texel k covers [k, k + 1)), so the sample position is
    ``u * side - 0.5``; the atlas tiles are padded so that bilinear reads at positions in
    [-1, side] (float rounding included) see the wrapped neighbours.
    """
    s = u * side
    s -= 0.5
    k = s * inv_side
    np.floor(k, out=k)
    k *= side
    s -= k
    return s


def _pack_atlas(pyramids: list[list[np.ndarray]], width: int = 4096) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pack every mip level of every texture into one uint8 atlas (shelf packing, tiles wrap-padded).

    Each ``S x S`` level becomes an ``(S + 3) x (S + 3)`` tile: one wrapped texel before and two after
    in both directions, so a bilinear read at any position in ``[-1, S]`` sees the wrapped texture.
    Level values are the box-filtered float means truncated to uint8.

    Args:
        pyramids: per texture, its list of levels ``[S_l x S_l x 3]`` (same sizes for every texture).

    Returns:
        atlas ``[Ha x Wa x 3]`` uint8; origin ``[K x 2]`` float64 atlas (x, y) of texel (0, 0) of key
        ``k = tex * n_levels + level``; side ``[K]`` float64 side of that level.
    """
    n_tex, n_levels = len(pyramids), len(pyramids[0])
    width = max(width, pyramids[0][0].shape[0] + 3)
    origin = np.zeros((n_tex * n_levels, 2))
    side = np.zeros(n_tex * n_levels)
    tiles: list[tuple[int, int, np.ndarray]] = []
    x = y = row_h = 0
    for lv in range(n_levels):
        for ti in range(n_tex):
            level = pyramids[ti][lv].astype(np.uint8)
            s = level.shape[0]
            tile = np.pad(level, ((1, 2), (1, 2), (0, 0)), mode="wrap")
            if x + s + 3 > width:
                x, y, row_h = 0, y + row_h, 0
            tiles.append((x, y, tile))
            origin[ti * n_levels + lv] = (x + 1, y + 1)
            side[ti * n_levels + lv] = s
            x += s + 3
            row_h = max(row_h, s + 3)
    height = y + row_h
    if height >= 32767:  # cv2.remap's limit on the source size
        raise ValueError(f"{n_tex} textures do not fit one texture atlas")
    atlas = np.zeros((height, width, 3), np.uint8)
    for x0, y0, tile in tiles:
        atlas[y0 : y0 + tile.shape[0], x0 : x0 + tile.shape[1]] = tile
    return atlas, origin, side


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
    return Renderer(
        Mesh.load(mesh_path),
        textures,
        world["rooms"],
        camera,
        surface_detail=surface_detail_of(world),
        detail_seed=int(world["seed"]),
    )


def surface_detail_of(world: dict[str, Any]) -> float:
    """The surface wear a dataset was rendered with, from its world.json; 0 for generator sim-1
    datasets (their config has no such key)."""
    return float((world.get("config") or {}).get("surface_detail", 0.0))
