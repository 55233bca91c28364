"""Ground-truth recipe: flux sign, skeleton connectivity, edges vs walls, node spacing."""

import numpy as np
import pytest
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.sim import groundtruth as gtm
from pipeline.sim.worlds import generate


def test_flux_sign_isolates_the_medial_axis():
    res = 0.05
    blocked = np.ones((60, 200), bool)
    blocked[10:50, 10:190] = False  # a 2 m x 9 m corridor
    F = gtm.flux(gtm.esdf(blocked, res), res)
    free = ~blocked
    printed = (F > -0.01) & free  # the appendix's threshold taken literally
    assert printed.sum() == free.sum()  # ... keeps all free space
    mask = gtm.medial_axis_mask(F, free, 0.01)
    rows = np.nonzero(mask[:, 60:140].any(axis=1))[0]
    assert set(rows.tolist()) <= {29, 30}  # only the centre line in the straight part
    assert mask.sum() < 0.1 * free.sum()


@pytest.fixture(scope="module")
def small_gt():
    world = generate("home-1", seed=5, scale=0.4)
    return world, gtm.compute(world)


def test_nodes_edges_basic(small_gt):
    _, gt = small_gt
    assert len(gt.nodes_xy) > 10
    assert len(gt.edges) >= len(gt.nodes_xy) - 1
    assert np.all(gt.edges[:, 0] < gt.edges[:, 1])
    assert np.all(gt.edge_geodesic_m > 0)
    # nodes sit in free space for the robot
    r, c = gt.node_px[:, 0], gt.node_px[:, 1]
    assert not gt.inflated[r, c].any()


def test_edges_never_cross_walls(small_gt):
    _, gt = small_gt
    blocked = gt.occupancy.astype(bool)
    for a, b in gt.edges:
        pa, pb = gt.nodes_xy[a], gt.nodes_xy[b]
        t = np.linspace(0, 1, 200)[:, None]
        pts = pa + (pb - pa) * t
        rr, cc = gt.cell_of(pts[:, 0], pts[:, 1])
        assert not blocked[rr, cc].any(), (a, b)


def test_one_gt_component_per_free_component(small_gt):
    _, gt = small_gt
    n = len(gt.nodes_xy)
    A = coo_matrix((np.ones(len(gt.edges)), (gt.edges[:, 0], gt.edges[:, 1])), shape=(n, n))
    _, node_comp = connected_components(A, directed=False)
    free_lab, _ = ndimage.label(~gt.inflated, structure=np.ones((3, 3)))
    node_free = free_lab[gt.node_px[:, 0], gt.node_px[:, 1]]
    for f in np.unique(node_free):
        assert len(np.unique(node_comp[node_free == f])) == 1
    _skel_lab, n_skel = ndimage.label(gt.skeleton, structure=np.ones((3, 3)))
    assert n_skel == len(np.unique(node_free))


def test_node_spacing(small_gt):
    _, gt = small_gt
    from scipy.spatial import cKDTree

    d, _ = cKDTree(gt.nodes_xy).query(gt.nodes_xy, k=2)
    assert d[:, 1].min() >= 0.2  # NMS 0.5 m, 0.25 m steps and 0.3 m NMS only near junctions


def test_headings(small_gt):
    _, gt = small_gt
    h = gt.headings(6)
    assert h.shape == (len(gt.nodes_xy), 6)
    diff = np.angle(np.exp(1j * (h[:, 1] - h[:, 0])))
    assert np.allclose(diff, np.pi / 3)
