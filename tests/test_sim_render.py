"""Renderer geometry: a known box at a known distance, and the camera model."""

import math

import numpy as np

from pipeline.sim.render import CAMERA_HEIGHT_M, Camera, Renderer, build_mesh, world_from_cam
from pipeline.sim.worlds import Box, Room, World


def _box_world() -> World:
    room = Room(0, "hall", -1.0, -3.0, 5.0, 3.0)
    box = Box((2.0, -1.0, 0.0), (2.5, 1.0, 2.0), (0, 0, 0, 0, 0, 0), kind="pillar")
    return World("test", "home", 0, 0, 1.0, 2.5, rooms=[room], boxes=[box])


def _renderer(w: int = 97, h: int = 73) -> Renderer:
    world = _box_world()
    tex = np.full((16, 16, 3), 200, np.uint8)
    return Renderer(build_mesh(world), [tex], world.to_json()["rooms"], Camera(w, h, 90.0))


def test_camera_keeps_hfov_and_square_pixels():
    cam = Camera(640, 360)
    assert math.isclose(cam.fx, cam.fy)
    assert math.isclose(2 * math.degrees(math.atan(cam.cx / cam.fx)), 121.04, rel_tol=1e-9)
    assert math.isclose(cam.vfov_deg, 2 * math.degrees(math.atan(180 / cam.fy)))
    T = world_from_cam(1.0, 2.0, math.pi / 2)
    assert np.allclose(T[:3, 2], [0, 1, 0], atol=1e-12)  # camera z (forward) = world +y
    assert np.allclose(T[:3, 0], [1, 0, 0], atol=1e-12)  # camera x (right) = world +x when facing +y
    assert math.isclose(T[2, 3], CAMERA_HEIGHT_M)


def test_box_depth_and_pixel_position():
    r = _renderer()
    depth = r.depth(0.0, 0.0, 0.0)
    cam = r.camera
    cy, cx = 36, 48  # pixel centres at integer + 0.5 -> this pixel looks straight ahead
    assert abs(depth[cy, cx] - 2.0) < 1e-4
    # the box spans y in [-1, 1] at x = 2: its left edge (y = +1) projects at u = cx - fx * 1 / 2
    row = np.isfinite(depth[cy]) & (depth[cy] < 2.6)
    cols = np.nonzero(row)[0]
    u_left = cam.cx - cam.fx * 0.5
    u_right = cam.cx + cam.fx * 0.5
    assert abs(cols.min() - u_left) <= 1.0
    assert abs(cols.max() + 1 - u_right) <= 1.0
    # off-axis pixel on the front face: distance along the ray = 2 / cos(angle)
    u = cx + 10
    ang = math.atan((u + 0.5 - cam.cx) / cam.fx)
    assert abs(depth[cy, u] - 2.0 / math.cos(ang)) < 1e-3


def test_render_shape_and_lighting():
    r = _renderer()
    img = r.render(0.0, 0.0, 0.0)
    assert img.shape == (73, 97, 3) and img.dtype == np.uint8
    assert img[36, 48].max() > 0  # lit surface
    back = r.render(0.0, 0.0, math.pi)  # nothing behind the camera but the floor / open sky
    assert back.shape == img.shape


def _wear_renderer(detail: float, seed: int = 0) -> Renderer:
    world = _box_world()
    tex = np.full((16, 16, 3), 200, np.uint8)
    return Renderer(
        build_mesh(world),
        [tex],
        world.to_json()["rooms"],
        Camera(97, 73, 90.0),
        surface_detail=detail,
        detail_seed=seed,
    )


def test_surface_wear_modulates_the_albedo_within_its_amplitude():
    plain = _wear_renderer(0.0).render(0.0, 0.0, 0.0).astype(np.float64)
    worn = _wear_renderer(0.3).render(0.0, 0.0, 0.0).astype(np.float64)
    face = plain[20:50, 30:66, 1]  # the box's front face, 2 m ahead, uniform texture
    ratio = worn[20:50, 30:66, 1] / face
    assert face.min() > 40  # lit, far from the uint8 limits
    assert ratio.min() >= 0.69 and ratio.max() <= 1.31  # 1 + 0.3 g with g in [-1, 1] (+ rounding)
    assert ratio.std() > 0.02  # the wear is visible
    # same seed -> same pixels; another seed -> another pattern
    assert np.array_equal(worn, _wear_renderer(0.3).render(0.0, 0.0, 0.0))
    assert not np.array_equal(worn, _wear_renderer(0.3, seed=1).render(0.0, 0.0, 0.0))


def test_surface_wear_has_no_texture_period():
    from pipeline.sim.render import _value_noise3

    table = np.random.default_rng(0).uniform(-1, 1, 1 << 16).astype(np.float32)
    rng = np.random.default_rng(1)
    pts = [rng.uniform(-20, 20, 4000), rng.uniform(-20, 20, 4000), rng.uniform(0, 2.5, 4000)]
    g = _value_noise3(table, pts, 0.1)
    assert g.min() >= -1.0 and g.max() <= 1.0 and g.std() > 0.2
    for period in (0.5, 0.8, 1.0, 1.5, 2.0, 3.0):  # the worlds' texture repeats (uv_m) and their multiples
        shifted = _value_noise3(table, [pts[0] + period, pts[1], pts[2]], 0.1)
        assert abs(np.corrcoef(g, shifted)[0, 1]) < 0.1
    # continuous: a point 1 mm away has nearly the same value
    near = _value_noise3(table, [pts[0] + 0.001, pts[1], pts[2]], 0.1)
    assert np.abs(near - g).max() < 0.1
