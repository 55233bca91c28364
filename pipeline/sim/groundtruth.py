"""Ground-truth topology of a simulated world, following the paper's appendix recipe.

occupancy 3D (0.05 m voxels) -> height slice z in [0.2, 1.2] m -> 2D grid -> robot-radius
inflation -> ESDF -> normalised-gradient flux -> medial-axis mask -> thinning -> pruning of
branches < 15 px -> nodes every 0.5 m (NMS 0.5 m, denser at junctions) -> GT edges (geodesic
along the skeleton < 1 m and line of sight) -> headings (tangent = ESDF gradient angle + 90 deg).

Grid convention: ``grid[row, col]`` with row = y index and col = x index; cell (0, 0) has its
lower-left corner at ``origin_m``; the centre of cell (r, c) is ``origin + (c + 0.5, r + 0.5) * res``.

The flux sign
-------------
The appendix defines ``F = -div(grad ESDF / |grad ESDF|)`` and prints the mask ``F > -0.01``.
Measured on a 2 m corridor (``tests/test_sim_groundtruth.py`` checks it): away from the medial
axis the unit gradient field is parallel, so ``F`` is 0 up to rounding, and ``F > -0.01`` keeps
100 % of the free space; on the medial axis the unit gradients from both walls meet head on,
``div < 0`` and ``F`` is large and positive (~ 2 / res = +40 per m at 0.05 m). The printed
threshold therefore only makes sense with the opposite sign convention (Siddiqi et al.'s average
outward flux, negative on the skeleton: ``div(n) < -0.01``). We keep the appendix's ``F`` and use
``F > |tau_flux| = +0.01`` (identical to ``div(n) < -0.01``), which isolates the medial axis.

Free space and the robot
------------------------
Obstacles are inflated by the robot radius before the ESDF, so the skeleton, the nodes and the
edges only use places the robot's centre can reach. Free components smaller than
``MIN_COMPONENT_M2`` (pockets behind furniture) get no skeleton.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from pipeline.sim.worlds import World, wrap_angle

__all__ = [
    "GTParams",
    "GroundTruth",
    "compute",
    "esdf",
    "flux",
    "height_slice",
    "line_of_sight",
    "medial_axis_mask",
    "occupancy_3d",
    "prune_branches",
]

log = logging.getLogger(__name__)

MIN_COMPONENT_M2 = 1.0  # free components smaller than this get no skeleton, m^2


@dataclass(frozen=True, kw_only=True)
class GTParams:
    resolution_m: float = 0.05  # voxel and grid cell size (paper), m
    z_min_m: float = 0.2  # height slice bottom (paper), m
    z_max_m: float = 1.2  # height slice top (paper), m
    robot_radius_m: float = 0.2  # obstacle inflation for the skeleton, m
    tau_flux: float = 0.01  # medial axis where F = -div(n) > tau_flux (see module doc), 1/m
    min_branch_px: int = 15  # prune skeleton branches shorter than this (paper L_min), px
    node_spacing_m: float = 0.5  # sampling step along branches (paper s), m
    nms_radius_m: float = 0.5  # non-maximum suppression radius (paper r_NMS), m
    junction_zone_m: float = 0.5  # branch samples within this arc length of a junction are denser, m
    junction_spacing_m: float = 0.25  # sampling step inside a junction zone, m
    junction_nms_m: float = 0.3  # NMS radius between two samples both inside junction zones, m
    edge_max_m: float = 1.0  # edges need a geodesic (skeleton) distance below this (paper d_max), m
    heading_window_m: float = 0.3  # Gaussian window of the gradient structure tensor for headings, m
    margin_m: float = 0.3  # grid margin around the building, m


@dataclass
class GroundTruth:
    """Everything the recipe produces (grids are ``[rows=y, cols=x]``)."""

    params: GTParams
    origin_m: tuple[float, float]
    occupancy: np.ndarray  # 2D slice, uint8, 1 = blocked
    inflated: np.ndarray  # bool, blocked for the robot centre
    esdf: np.ndarray  # float32, m (+ free, - inside obstacles), on the inflated grid
    flux: np.ndarray  # float32, F = -div(n), 1/m
    skeleton: np.ndarray  # bool, thinned and pruned
    nodes_xy: np.ndarray  # [N x 2] float64, m
    node_px: np.ndarray  # [N x 2] int (row, col)
    junction: np.ndarray  # [N] bool
    tangent_rad: np.ndarray  # [N] float64
    edges: np.ndarray  # [E x 2] int (a < b)
    edge_geodesic_m: np.ndarray  # [E] float64
    stats: dict[str, Any] = field(default_factory=dict)

    def cell_of(self, x_m: np.ndarray | float, y_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of world points (clipped into the grid)."""
        res = self.params.resolution_m
        c = np.floor((np.asarray(x_m) - self.origin_m[0]) / res).astype(np.int64)
        r = np.floor((np.asarray(y_m) - self.origin_m[1]) / res).astype(np.int64)
        return np.clip(r, 0, self.occupancy.shape[0] - 1), np.clip(c, 0, self.occupancy.shape[1] - 1)

    def headings(self, k: int) -> np.ndarray:
        """``[N x k]`` headings ``theta_tan + j * 2 pi / k`` wrapped to (-pi, pi]."""
        j = np.arange(k)[None, :] * (2 * math.pi / k)
        return wrap_angle(self.tangent_rad[:, None] + j)


# ----------------------------------------------------------------------------------------------
# occupancy


def occupancy_3d(world: World, params: GTParams) -> tuple[np.ndarray, tuple[float, float]]:
    """Voxelise the world's boxes (a voxel is occupied when a box overlaps its interior).

    Returns:
        ``O [nz x ny x nx]`` bool (z from the floor up, in voxels of ``resolution_m``) and the
        ``origin_m`` (x, y) of voxel column (0, 0)'s corner. Floors and ceilings are not obstacles.
    """
    res = params.resolution_m
    x0, y0, x1, y1 = world.bounds
    ox, oy = x0 - params.margin_m, y0 - params.margin_m
    nx = math.ceil((x1 + params.margin_m - ox) / res)
    ny = math.ceil((y1 + params.margin_m - oy) / res)
    nz = math.ceil(world.wall_height_m / res)
    occ = np.zeros((nz, ny, nx), bool)
    eps = 1e-6
    for b in world.boxes:
        if b.kind in ("floor", "ceiling"):
            continue
        i0 = max(math.floor((b.lo[0] - ox) / res + eps), 0)
        i1 = min(math.ceil((b.hi[0] - ox) / res - eps), nx)
        j0 = max(math.floor((b.lo[1] - oy) / res + eps), 0)
        j1 = min(math.ceil((b.hi[1] - oy) / res - eps), ny)
        k0 = max(math.floor(b.lo[2] / res + eps), 0)
        k1 = min(math.ceil(b.hi[2] / res - eps), nz)
        if i1 > i0 and j1 > j0 and k1 > k0:
            occ[k0:k1, j0:j1, i0:i1] = True
    # outside the building footprint counts as blocked (the robot never leaves the building)
    inside = np.zeros((ny, nx), bool)
    for r in world.rooms:
        j0, j1 = round((r.y0 - oy) / res), round((r.y1 - oy) / res)
        i0, i1 = round((r.x0 - ox) / res), round((r.x1 - ox) / res)
        inside[j0:j1, i0:i1] = True
    occ[:, ~inside] = True
    return occ, (ox, oy)


def height_slice(occ3d: np.ndarray, params: GTParams) -> np.ndarray:
    """``G(x, y) = max over voxels with centre z in [z_min, z_max] of O``: ``[ny x nx]`` uint8."""
    res = params.resolution_m
    zc = (np.arange(occ3d.shape[0]) + 0.5) * res
    sel = (zc >= params.z_min_m) & (zc <= params.z_max_m)
    return occ3d[sel].any(axis=0).astype(np.uint8)


def esdf(blocked: np.ndarray, resolution_m: float) -> np.ndarray:
    """Euclidean signed distance (scipy EDT): +distance to the nearest obstacle cell in free space,
    -distance to the nearest free cell inside obstacles; ``[ny x nx]`` float32, m."""
    b = blocked.astype(bool)
    d_free = ndimage.distance_transform_edt(~b) * resolution_m
    d_obs = ndimage.distance_transform_edt(b) * resolution_m
    return (d_free - d_obs).astype(np.float32)


def flux(sdf: np.ndarray, resolution_m: float) -> np.ndarray:
    """``F = -div(grad ESDF / |grad ESDF|)`` with central differences, ``[ny x nx]`` float32, 1/m."""
    gy, gx = np.gradient(sdf.astype(np.float64), resolution_m)
    mag = np.hypot(gx, gy)
    mag[mag < 1e-9] = 1.0
    nx, ny = gx / mag, gy / mag
    div = np.gradient(nx, resolution_m, axis=1) + np.gradient(ny, resolution_m, axis=0)
    return (-div).astype(np.float32)


def medial_axis_mask(F: np.ndarray, free: np.ndarray, tau_flux: float) -> np.ndarray:
    """Coarse medial axis: free cells with ``F > tau_flux`` (see the module doc for the sign)."""
    return (tau_flux < F) & free


# ----------------------------------------------------------------------------------------------
# skeleton graph helpers

_OFFSETS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _degree(skel: np.ndarray) -> np.ndarray:
    k = np.ones((3, 3), np.int32)
    k[1, 1] = 0
    return ndimage.convolve(skel.astype(np.int32), k, mode="constant") * skel


_RING = [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)]


def _junctions(skel: np.ndarray) -> np.ndarray:
    """Skeleton pixels where >= 3 branches meet (crossing number of the 8-ring >= 3)."""
    pad = np.pad(skel.astype(np.int8), 1)
    H, W = skel.shape
    ring = [pad[1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W] for dr, dc in _RING]
    crossings = np.zeros((H, W), np.int32)
    for i in range(8):
        crossings += (ring[i] == 0) & (ring[(i + 1) % 8] == 1)
    return skel & (crossings >= 3)


def prune_branches(skel: np.ndarray, min_px: int, passes: int = 3) -> np.ndarray:
    """Remove end branches (endpoint to junction) shorter than ``min_px`` pixels.

    Branches joining two endpoints (a whole isolated component) are kept.
    """
    skel = skel.copy()
    H, W = skel.shape
    for _ in range(passes):
        deg = _degree(skel)
        junc = _junctions(skel)
        ends = np.argwhere((deg == 1) & skel)
        removed = 0
        for r0, c0 in ends:
            if not skel[r0, c0]:
                continue
            path = [(r0, c0)]
            seen = {(r0, c0)}
            r, c = r0, c0
            reached_junction = False
            while len(path) <= min_px:
                nbrs = [
                    (r + dr, c + dc)
                    for dr, dc in _OFFSETS
                    if 0 <= r + dr < H and 0 <= c + dc < W and skel[r + dr, c + dc] and (r + dr, c + dc) not in seen
                ]
                if not nbrs:
                    break
                if len(nbrs) > 1 or junc[nbrs[0]]:
                    reached_junction = True
                    break
                r, c = nbrs[0]
                seen.add((r, c))
                path.append((r, c))
            if reached_junction and len(path) < min_px:
                for p in path:
                    skel[p] = False
                removed += 1
        if removed == 0:
            break
        from skimage.morphology import skeletonize

        skel = skeletonize(skel)
    return skel


def _pixel_graph(skel: np.ndarray, res: float) -> tuple[np.ndarray, sparse.csr_matrix]:
    """Skeleton pixels ``[P x 2]`` (row, col) and their 8-neighbour sparse adjacency (m weights)."""
    pix = np.argwhere(skel)
    index = -np.ones(skel.shape, np.int64)
    index[pix[:, 0], pix[:, 1]] = np.arange(len(pix))
    rows, cols, w = [], [], []
    H, W = skel.shape
    for dr, dc in _OFFSETS:
        rr, cc = pix[:, 0] + dr, pix[:, 1] + dc
        ok = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
        j = np.full(len(pix), -1)
        j[ok] = index[rr[ok], cc[ok]]
        m = j >= 0
        rows.append(np.nonzero(m)[0])
        cols.append(j[m])
        w.append(np.full(m.sum(), math.hypot(dr, dc) * res))
    A = sparse.csr_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(len(pix), len(pix)))
    return pix, A


def line_of_sight(blocked: np.ndarray, a_rc: np.ndarray, b_rc: np.ndarray) -> bool:
    """True when the segment between cells ``a`` and ``b`` (row, col) crosses no blocked cell."""
    n = int(max(abs(b_rc[0] - a_rc[0]), abs(b_rc[1] - a_rc[1])) * 2) + 2
    t = np.linspace(0.0, 1.0, n)
    r = np.rint(a_rc[0] + (b_rc[0] - a_rc[0]) * t).astype(np.int64)
    c = np.rint(a_rc[1] + (b_rc[1] - a_rc[1]) * t).astype(np.int64)
    return not bool(blocked[r, c].any())


# ----------------------------------------------------------------------------------------------
# the recipe


def compute(world: World, params: GTParams | None = None) -> GroundTruth:
    """Run the whole ground-truth recipe on ``world`` (see the module docstring)."""
    from skimage.morphology import skeletonize

    p = params or GTParams()
    res = p.resolution_m
    occ3d, origin = occupancy_3d(world, p)
    G = height_slice(occ3d, p)
    blocked = G.astype(bool)
    inflated = blocked | (ndimage.distance_transform_edt(~blocked) * res <= p.robot_radius_m)
    free = ~inflated
    # drop tiny free pockets
    lab, n_lab = ndimage.label(free, structure=np.ones((3, 3)))
    sizes = np.bincount(lab.ravel(), minlength=n_lab + 1) * res * res
    keep = sizes >= MIN_COMPONENT_M2
    keep[0] = False
    free_kept = keep[lab]
    sdf = esdf(inflated, res)
    F = flux(sdf, res)
    mask = medial_axis_mask(F, free_kept, p.tau_flux)
    raw_fraction = float(mask.sum() / max(free_kept.sum(), 1))
    # fill pinholes of the coarse mask (they would thin into tiny loops); 16 px = 0.04 m^2
    from skimage.morphology import remove_small_holes

    mask = remove_small_holes(mask, max_size=16) & free_kept
    skel = skeletonize(mask)
    skel = _bridge_fragments(skel, free_kept, lab, sdf, res)
    skel = prune_branches(skel, p.min_branch_px)
    # drop tiny skeleton specks (components of a few pixels left by thinning)
    slab, ns = ndimage.label(skel, structure=np.ones((3, 3)))
    ssize = np.bincount(slab.ravel(), minlength=ns + 1)
    skel = skel & (ssize[slab] >= 3)
    nodes_px, junction, _branch_of = _sample_nodes(skel, free_kept, p)
    pix, A = _pixel_graph(skel, res)
    edges, geod, fallback = _edges(nodes_px, pix, A, blocked, p)
    tangent = _tangents(sdf, nodes_px, p)
    xy = np.stack([origin[0] + (nodes_px[:, 1] + 0.5) * res, origin[1] + (nodes_px[:, 0] + 0.5) * res], axis=1).astype(
        np.float64
    )
    stats = {
        "grid_shape": list(G.shape),
        "free_components": int(keep.sum()),
        "medial_mask_fraction_of_free": raw_fraction,
        "skeleton_px": int(skel.sum()),
        "nodes": len(xy),
        "junction_nodes": int(junction.sum()),
        "edges": len(edges),
        "fallback_edges": int(fallback),
    }
    log.info("ground truth: %d nodes (%d junctions), %d edges", len(xy), junction.sum(), len(edges))
    return GroundTruth(
        params=p,
        origin_m=origin,
        occupancy=G,
        inflated=inflated,
        esdf=sdf,
        flux=F,
        skeleton=skel,
        nodes_xy=xy,
        node_px=nodes_px,
        junction=junction,
        tangent_rad=tangent,
        edges=edges,
        edge_geodesic_m=geod,
        stats=stats,
    )


def _bridge_fragments(skel: np.ndarray, free: np.ndarray, lab: np.ndarray, sdf: np.ndarray, res: float) -> np.ndarray:
    """Join skeleton fragments that share one free component (thinning can leave gaps).

    Each extra fragment is linked to the rest along the minimum-cost free path with cost
    ``1 / ESDF^2`` (which follows the ridge of the distance field), so every free component
    gives one connected skeleton.
    """
    from skimage.graph import MCP_Geometric

    skel = skel.copy()
    slab, ns = ndimage.label(skel, structure=np.ones((3, 3)))
    if ns <= 1:
        return skel
    comp_of_frag = np.zeros(ns + 1, np.int64)
    for f in range(1, ns + 1):
        rr, cc = np.nonzero(slab == f)
        comp_of_frag[f] = lab[rr[0], cc[0]]
    cost = np.where(free, 1.0 / np.maximum(sdf, res) ** 2, np.inf)
    for comp in np.unique(comp_of_frag[1:]):
        frags = [f for f in range(1, ns + 1) if comp_of_frag[f] == comp]
        if len(frags) <= 1 or comp == 0:
            continue
        # grow from the largest fragment, attaching the nearest remaining one each time
        sizes = [(slab == f).sum() for f in frags]
        tree = slab == frags[int(np.argmax(sizes))]
        remaining = set(frags) - {frags[int(np.argmax(sizes))]}
        while remaining:
            mcp = MCP_Geometric(cost)
            starts = np.argwhere(tree)
            cum, _ = mcp.find_costs(starts)
            best_f, best_c, best_pt = None, np.inf, None
            for f in remaining:
                pts = np.argwhere(slab == f)
                c = cum[pts[:, 0], pts[:, 1]]
                i = int(np.argmin(c))
                if c[i] < best_c:
                    best_f, best_c, best_pt = f, c[i], pts[i]
            if best_f is None or not np.isfinite(best_c):
                break
            path = mcp.traceback(tuple(best_pt))
            for r, c in path:
                skel[r, c] = True
                tree[r, c] = True
            tree |= slab == best_f
            remaining.discard(best_f)
    from skimage.morphology import skeletonize

    return skeletonize(skel)


def _sample_nodes(skel: np.ndarray, free: np.ndarray, p: GTParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Junction nodes + regular samples along branches, then NMS.

    Returns node pixels ``[N x 2]`` (row, col), junction flags ``[N]`` and branch ids ``[N]``
    (-1 for junction nodes).
    """
    res = p.resolution_m
    jmask = _junctions(skel)
    jlab, nj = ndimage.label(jmask, structure=np.ones((3, 3)))
    cands: list[tuple[int, int, int, int, bool]] = []  # (priority, row, col, branch, in_zone)
    junction_px = []
    for j in range(1, nj + 1):
        pts = np.argwhere(jlab == j)
        cen = pts.mean(axis=0)
        best = pts[int(np.argmin(((pts - cen) ** 2).sum(axis=1)))]
        junction_px.append(best)
        cands.append((0, int(best[0]), int(best[1]), -1, True))
    # branches = skeleton minus junction pixels; arc length = geodesic distance from one end
    pix, A = _pixel_graph(skel, res)
    index = -np.ones(skel.shape, np.int64)
    index[pix[:, 0], pix[:, 1]] = np.arange(len(pix))
    branches = skel & ~jmask
    blab, nb = ndimage.label(branches, structure=np.ones((3, 3)))
    jarr = np.array(junction_px) if junction_px else np.zeros((0, 2))
    A = A.tocsr()
    pix_lab = blab[pix[:, 0], pix[:, 1]]
    order = np.argsort(pix_lab, kind="stable")
    bounds = np.searchsorted(pix_lab[order], np.arange(nb + 2))
    for b in range(1, nb + 1):
        ids = order[bounds[b] : bounds[b + 1]]
        if len(ids) == 0:
            continue
        sub = A[ids][:, ids]
        d0 = csgraph.dijkstra(sub, directed=False, indices=0)
        d0[~np.isfinite(d0)] = -1
        end_a = int(np.argmax(d0))
        arc = csgraph.dijkstra(sub, directed=False, indices=end_a)
        arc[~np.isfinite(arc)] = 0.0
        length = float(arc.max())
        end_b = int(np.argmax(arc))
        end_j = []
        for e in (end_a, end_b):
            q = pix[ids[e]]
            end_j.append(bool(len(jarr) > 0 and np.min(np.abs(jarr - q).max(axis=1)) <= 3))
        n_reg = max(1, round(length / p.node_spacing_m))
        s_reg = np.linspace(0.0, length, n_reg + 1)
        s_all = list(s_reg)
        zone = p.junction_zone_m
        extra = np.arange(p.junction_spacing_m, min(zone, length) + 1e-9, p.junction_spacing_m)
        if end_j[0]:
            s_all += list(extra)
        if end_j[1]:
            s_all += list(length - extra)
        for s_pos in np.unique(np.clip(np.round(np.asarray(s_all), 4), 0.0, length)):
            band = np.nonzero(np.abs(arc - s_pos) <= 0.75 * res)[0]
            if len(band) == 0:
                band = np.array([int(np.argmin(np.abs(arc - s_pos)))])
            nc, cl = csgraph.connected_components(sub[band][:, band], directed=False)
            in_zone = (end_j[0] and s_pos <= zone + 1e-9) or (end_j[1] and length - s_pos <= zone + 1e-9)
            regular = bool(np.min(np.abs(s_reg - s_pos)) < 1e-6)
            prio = 1 if (in_zone or not regular) else 2
            for k in range(nc):
                members = band[cl == k]
                best = members[int(np.argmin(np.abs(arc[members] - s_pos)))]
                q = pix[ids[best]]
                cands.append((prio, int(q[0]), int(q[1]), b, bool(in_zone)))
    # NMS: junctions first, then zone samples, then regular samples; suppression needs line of
    # sight and is never between two samples of the same branch (those are spaced by design)
    cands.sort(key=lambda c: (c[0], c[1], c[2]))
    kept: list[tuple[int, int, int, int, bool]] = []
    kept_xy = np.zeros((0, 2))
    blocked = ~free
    for cand in cands:
        _, r, c, br, zone_c = cand
        if len(kept):
            d = np.hypot(kept_xy[:, 0] - r, kept_xy[:, 1] - c) * res
            bad = False
            for k in np.nonzero(d < p.nms_radius_m - 1e-9)[0]:
                kr = kept[k]
                if br >= 0 and kr[3] == br:
                    if d[k] < 0.8 * p.junction_spacing_m:  # same branch: only true duplicates
                        bad = True
                        break
                    continue
                radius = p.junction_nms_m if (zone_c and kr[4] and kr[3] >= 0 and br >= 0) else p.nms_radius_m
                if d[k] < radius - 1e-9 and line_of_sight(blocked, np.array([r, c]), np.array([kr[1], kr[2]])):
                    bad = True
                    break
            if bad:
                continue
        kept.append(cand)
        kept_xy = np.vstack([kept_xy, [r, c]])
    # stable order: by (row, col)
    kept.sort(key=lambda c: (c[1], c[2]))
    px = np.array([[k[1], k[2]] for k in kept], np.int64).reshape(-1, 2)
    junction = np.array([k[3] < 0 for k in kept], bool)
    branch = np.array([k[3] for k in kept], np.int64)
    return px, junction, branch


def _order_path(pts: np.ndarray) -> np.ndarray:
    """Order the pixels of one branch from one end to the other (greedy 8-neighbour walk)."""
    if len(pts) <= 2:
        return pts
    s = {tuple(p) for p in pts.tolist()}

    def nbrs(q: tuple[int, int]) -> list[tuple[int, int]]:
        return [(q[0] + dr, q[1] + dc) for dr, dc in _OFFSETS if (q[0] + dr, q[1] + dc) in s]

    ends = [q for q in s if len(nbrs(q)) <= 1]
    start = min(ends) if ends else min(s)
    order = [start]
    seen = {start}
    cur = start
    while True:
        nxt = [q for q in nbrs(cur) if q not in seen]
        if not nxt:
            break
        # prefer 4-neighbours (keeps the walk on the curve)
        nxt.sort(key=lambda q: (abs(q[0] - cur[0]) + abs(q[1] - cur[1]), q))
        cur = nxt[0]
        seen.add(cur)
        order.append(cur)
    return np.array(order, np.int64)


def _edges(
    nodes_px: np.ndarray, pix: np.ndarray, A: sparse.csr_matrix, blocked: np.ndarray, p: GTParams
) -> tuple[np.ndarray, np.ndarray, int]:
    """GT edges: geodesic along the skeleton < edge_max_m and line of sight on the occupancy grid.

    A fallback adds skeleton-consecutive node pairs (touching Voronoi cells along the skeleton)
    where the first rule left a skeleton component split into several node groups.
    """
    if len(nodes_px) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0), 0
    index = {tuple(q): i for i, q in enumerate(pix.tolist())}
    node_pix = np.array([index[tuple(q)] for q in nodes_px.tolist()], np.int64)
    pix_to_node = -np.ones(len(pix), np.int64)
    pix_to_node[node_pix] = np.arange(len(nodes_px))
    found: dict[tuple[int, int], float] = {}
    for a, src in enumerate(node_pix):
        dist = csgraph.dijkstra(A, directed=False, indices=int(src), limit=p.edge_max_m)
        reach = np.nonzero(np.isfinite(dist) & (pix_to_node >= 0))[0]
        for q in reach:
            b = int(pix_to_node[q])
            if b <= a or dist[q] >= p.edge_max_m:
                continue
            if line_of_sight(blocked, nodes_px[a], nodes_px[b]):
                found[(a, b)] = float(dist[q])
    # fallback: keep each skeleton component connected
    fallback = 0
    dist_all, _, sources = csgraph.dijkstra(
        A, directed=False, indices=node_pix, min_only=True, return_predecessors=True
    )
    owner = np.where(sources >= 0, pix_to_node[np.maximum(sources, 0)], -1)
    coo = A.tocoo()
    n = len(nodes_px)
    gi = [a for a, _ in found]
    gj = [b for _, b in found]
    ng, lab = csgraph.connected_components(
        sparse.coo_matrix((np.ones(len(gi)), (gi, gj)), shape=(n, n)), directed=False
    )
    if ng > 1:
        cand: dict[tuple[int, int], float] = {}
        for u, v in zip(coo.row, coo.col, strict=True):
            a, b = int(owner[u]), int(owner[v])
            if a < 0 or b < 0 or a == b or lab[a] == lab[b]:
                continue
            key = (min(a, b), max(a, b))
            g = dist_all[u] + dist_all[v] + float(A[u, v])
            cand[key] = min(cand.get(key, np.inf), g)
        # add the shortest candidate links first until components merge (Kruskal on groups)
        parent = list(range(ng))

        def find(x: int) -> int:
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        for (a, b), g in sorted(cand.items(), key=lambda kv: (kv[1], kv[0])):
            ra, rb = find(int(lab[a])), find(int(lab[b]))
            if ra != rb:
                parent[ra] = rb
                found[(a, b)] = g
                fallback += 1
    keys = sorted(found)
    edges = np.array(keys, np.int64).reshape(-1, 2)
    geod = np.array([found[k] for k in keys], np.float64)
    return edges, geod, fallback


def _tangents(sdf: np.ndarray, nodes_px: np.ndarray, p: GTParams) -> np.ndarray:
    """Tangent heading per node: principal ESDF-gradient direction + 90 deg, rad.

    On the medial axis the gradient itself flips sign, so the direction is taken from the local
    structure tensor ``sum g g^T`` (Gaussian window, "ComputePrincipalDirection" of the appendix):
    ``theta_grad = atan2(2 Jxy, Jxx - Jyy) / 2``, ``theta_tan = theta_grad + pi / 2``.
    """
    if len(nodes_px) == 0:
        return np.zeros(0)
    gy, gx = np.gradient(sdf.astype(np.float64), p.resolution_m)
    sigma = p.heading_window_m / p.resolution_m
    jxx = ndimage.gaussian_filter(gx * gx, sigma)
    jyy = ndimage.gaussian_filter(gy * gy, sigma)
    jxy = ndimage.gaussian_filter(gx * gy, sigma)
    r, c = nodes_px[:, 0], nodes_px[:, 1]
    theta_grad = 0.5 * np.arctan2(2 * jxy[r, c], jxx[r, c] - jyy[r, c])
    return wrap_angle(theta_grad + math.pi / 2)
