"""Rollout API: a robot agent moving through a written simulated dataset (for BASS navigation).

The agent is a disc of radius ``robot_radius_m`` with unicycle kinematics on the floor plane
(world frame: x, y in m, z up, yaw counter-clockwise from +x). Collisions are checked against
the dataset's occupancy grid (``occupancy.npy``, 1 = blocked): a position collides when the
distance from its cell to the nearest blocked cell is below the radius. Views come from the
same renderer that wrote the dataset, rebuilt from the dataset's files.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy import ndimage

from pipeline.artifacts import DatasetLayout, read_json, read_table
from pipeline.errors import UserError

__all__ = ["Agent"]


class Agent:
    """A simulated robot in one world.

    Args:
        renderer: a :class:`pipeline.sim.render.Renderer` (None = no images, ``observe`` raises).
        occupancy: ``[ny x nx]`` uint8/bool, 1 = blocked (row = y, col = x).
        origin_m: (x, y) of cell (0, 0)'s lower-left corner; resolution_m: cell size.
        nodes_xy: ``[N x 2]`` GT node positions, m.
        robot_radius_m: collision radius, m.
    """

    def __init__(
        self,
        renderer: object | None,
        occupancy: np.ndarray,
        origin_m: tuple[float, float],
        resolution_m: float,
        nodes_xy: np.ndarray,
        robot_radius_m: float = 0.2,
    ) -> None:
        self.renderer = renderer
        self.occupancy = np.asarray(occupancy).astype(bool)
        self.origin_m = (float(origin_m[0]), float(origin_m[1]))
        self.resolution_m = float(resolution_m)
        self.nodes_xy = np.asarray(nodes_xy, np.float64).reshape(-1, 2)
        self.robot_radius_m = float(robot_radius_m)
        self.clearance_m = ndimage.distance_transform_edt(~self.occupancy) * self.resolution_m
        self._free = self.clearance_m >= self.robot_radius_m
        self._geo_cache: dict[tuple[int, int], np.ndarray] = {}
        self._tree = None
        self._pose = (0.0, 0.0, 0.0)
        if len(self.nodes_xy):
            x, y = self.nodes_xy[0]
            self._pose = (float(x), float(y), 0.0)

    @classmethod
    def from_dataset(
        cls,
        layout: DatasetLayout | str | Path,
        width: int | None = None,
        height: int | None = None,
        robot_radius_m: float = 0.2,
    ) -> Agent:
        """Agent for a dataset written by ``simulate`` (renderer at ``width x height``, default the dataset's)."""
        from pipeline.sim.render import load_renderer

        layout = layout if isinstance(layout, DatasetLayout) else DatasetLayout(Path(layout))
        if not layout.occupancy.is_file():
            raise UserError(layout.occupancy, "missing: the agent needs a simulated dataset")
        occ = np.load(layout.occupancy, allow_pickle=False)
        meta = read_json(layout.occupancy_json)
        nodes = read_table(layout.nodes, "nodes").to_pydict()
        xy = (
            np.stack([np.asarray(nodes["x_m"]), np.asarray(nodes["y_m"])], axis=1) if nodes["x_m"] else np.zeros((0, 2))
        )
        renderer = load_renderer(layout.root, width, height)
        return cls(renderer, occ, tuple(meta["origin_m"]), float(meta["resolution_m"]), xy, robot_radius_m)

    # state ------------------------------------------------------------------------------------
    @property
    def pose(self) -> tuple[float, float, float]:
        """Current ``(x_m, y_m, yaw_rad)``."""
        return self._pose

    def _cell(self, x_m: float, y_m: float) -> tuple[int, int] | None:
        c = math.floor((x_m - self.origin_m[0]) / self.resolution_m)
        r = math.floor((y_m - self.origin_m[1]) / self.resolution_m)
        if 0 <= r < self.occupancy.shape[0] and 0 <= c < self.occupancy.shape[1]:
            return r, c
        return None

    def collides(self, x_m: float, y_m: float) -> bool:
        """True when the robot disc at (x, y) overlaps an obstacle (or leaves the grid)."""
        rc = self._cell(x_m, y_m)
        return rc is None or not bool(self._free[rc])

    def reset(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Place the agent (no collision check; use :meth:`collides` to validate a start)."""
        self._pose = (float(x_m), float(y_m), float(math.atan2(math.sin(yaw_rad), math.cos(yaw_rad))))

    def kidnap(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Teleport the agent (the kidnapped-robot event of the navigation experiments)."""
        self.reset(x_m, y_m, yaw_rad)

    def step(self, v_mps: float, omega_radps: float, dt_s: float) -> bool:
        """Drive with linear speed ``v`` and turn rate ``omega`` for ``dt`` seconds (unicycle,
        integrated in sub-steps of <= 2.5 cm). Returns True when it collided; then the agent stays
        at the pose it had before this call."""
        x, y, yaw = self._pose
        dist = abs(v_mps * dt_s)
        n = max(1, math.ceil(dist / (0.5 * self.resolution_m)))
        h = dt_s / n
        for _ in range(n):
            if abs(omega_radps) > 1e-9:
                nyaw = yaw + omega_radps * h
                r = v_mps / omega_radps
                x += r * (math.sin(nyaw) - math.sin(yaw))
                y -= r * (math.cos(nyaw) - math.cos(yaw))
                yaw = nyaw
            else:
                x += v_mps * h * math.cos(yaw)
                y += v_mps * h * math.sin(yaw)
            if self.collides(x, y):
                return True
        self._pose = (x, y, math.atan2(math.sin(yaw), math.cos(yaw)))
        return False

    # sensing ------------------------------------------------------------------------------------
    def observe(self) -> np.ndarray:
        """RGB view of the current pose: ``[H x W x 3]`` uint8."""
        if self.renderer is None:
            raise RuntimeError("this agent has no renderer")
        x, y, yaw = self._pose
        return self.renderer.render(x, y, yaw)  # type: ignore[attr-defined]

    def ranges(self, beam_rad: np.ndarray, max_range_m: float = 3.0) -> np.ndarray:
        """Forward range scan: distance (m) from the robot centre along each beam (robot frame,
        0 = ahead, counter-clockwise positive) to the first blocked occupancy cell, capped at
        ``max_range_m``; a planar depth scan, the horizon row a depth camera would see."""
        x, y, yaw = self._pose
        step = 0.5 * self.resolution_m
        d = np.arange(step, max_range_m + step, step)
        out = np.full(len(beam_rad), float(max_range_m))
        for k, a in enumerate(np.asarray(beam_rad, dtype=np.float64)):
            px = x + d * math.cos(yaw + a)
            py = y + d * math.sin(yaw + a)
            c = np.floor((px - self.origin_m[0]) / self.resolution_m).astype(np.int64)
            r = np.floor((py - self.origin_m[1]) / self.resolution_m).astype(np.int64)
            inside = (r >= 0) & (r < self.occupancy.shape[0]) & (c >= 0) & (c < self.occupancy.shape[1])
            hit = ~inside
            hit[inside] = self.occupancy[r[inside], c[inside]]
            if hit.any():
                out[k] = float(d[int(np.argmax(hit))])
        return out

    def geodesic_to(self, x_m: float, y_m: float) -> float:
        """Free-space shortest-path distance (m) from the current position to (x, y) for the robot
        disc (8-connected grid geodesic, skimage MCP); ``inf`` when unreachable. The distance field
        of each goal cell is cached."""
        from skimage.graph import MCP_Geometric

        goal = self._cell(x_m, y_m)
        here = self._cell(self._pose[0], self._pose[1])
        if goal is None or here is None:
            return math.inf
        if goal not in self._geo_cache:
            cost = np.where(self._free, 1.0, np.inf)
            if not self._free[goal]:
                return math.inf
            cum, _ = MCP_Geometric(cost, fully_connected=True).find_costs([goal])
            self._geo_cache[goal] = cum * self.resolution_m
        d = float(self._geo_cache[goal][here])
        return d if np.isfinite(d) else math.inf

    def nearest_node(self, x_m: float | None = None, y_m: float | None = None) -> int:
        """Nearest GT node (Euclidean, ties to the smaller id) of (x, y), default the agent's position."""
        from pipeline.sim.streams import nearest_node

        if len(self.nodes_xy) == 0:
            raise RuntimeError("this world has no GT nodes")
        if x_m is None or y_m is None:
            x_m, y_m = self._pose[0], self._pose[1]
        return int(nearest_node(self.nodes_xy, np.array([[x_m, y_m]], np.float64))[0])
