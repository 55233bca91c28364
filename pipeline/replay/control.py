"""Local controllers for BASS: drive from the current view towards one subgoal image.

Both controllers sit behind one interface, :class:`LocalController`:
``act(observation, target) -> Command`` with ``observation`` what the robot senses now
(:class:`Observation`: the frame's local features and a forward range scan) and ``target`` the
subgoal (:class:`Target`: the subgoal image's local features and, for the privileged controller
only, its recorded pose).

- :class:`ImageController` (the one the headline numbers use) sees images only, plus a forward
  range scan for obstacles. It matches the current frame's local features with the subgoal
  image's (faiss mutual nearest neighbours, the map's own stored features), estimates the
  relative pose with an essential matrix (cv2 USAC-MAGSAC + ``recoverPose``, the rendered camera's
  intrinsics) and steers towards the subgoal camera's centre; when the derotated parallax is small
  it is at the subgoal's place and turns in place to the subgoal's heading, and it stops when
  both are small. With too few matches it turns in place (no overlap). The paper's controllers
  (ViNT, NoMaD) are learned policies; this is a classical visual-servoing stand-in, not an
  imitation of them.
- :class:`PrivilegedController` knows the robot's true pose and the subgoal image's recorded pose
  and drives along the occupancy grid's geodesic, with Gaussian noise on its commands: an upper
  bound that isolates BASS (localization, planning, subgoals, replanning) from local control.

Obstacles: the range scan (:meth:`pipeline.sim.rollout.Agent.ranges`) is a planar scan of the
occupancy grid, the horizon row a depth camera would give. The paper's robot sees RGB only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

__all__ = [
    "Command",
    "ImageController",
    "LocalController",
    "Observation",
    "PrivilegedController",
    "Target",
    "relative_pose",
]


@dataclass
class Observation:
    """What the robot senses at one step.

    keypoints: [M x 2] px of the full-size frame (COLMAP convention); descriptors: [M x D] local
    descriptors; ranges_m: [B] free range along each beam of ``beam_rad`` (robot frame, 0 = ahead,
    counter-clockwise positive); pose: the true (x, y, yaw), read by the privileged controller only.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    ranges_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    beam_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pose: tuple[float, float, float] | None = None


@dataclass
class Target:
    """A subgoal image: its local features (keypoints in px of the full-size image) and recorded pose."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    pose: tuple[float, float, float] | None = None
    vertex: int = -1


@dataclass
class Command:
    """(v m/s, omega rad/s) and what the controller saw: status is 'drive', 'align', 'arrived',
    'search' (no overlap: turning in place) or 'blocked' (obstacle ahead); matches: inlier matches
    with the subgoal image (-1 for the privileged controller); bearing_rad: the direction it steers
    to (robot frame, left positive); parallax_deg: the derotated parallax (progress cue)."""

    v: float
    omega: float
    status: str
    matches: int = -1
    bearing_rad: float = float("nan")
    parallax_deg: float = float("nan")


class LocalController(Protocol):
    """What the navigation loop drives: one command per step towards a subgoal image."""

    max_w: float

    def reset(self) -> None: ...

    def act(self, obs: Observation, target: Target) -> Command: ...


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def relative_pose(
    kp_cur: np.ndarray, kp_sub: np.ndarray, K: np.ndarray, threshold_px: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(R, t, inlier mask) with ``x_sub = R x_cur + t`` from matched pixels [K x 2] of the two views
    (essential matrix, USAC-MAGSAC, cheirality check of ``cv2.recoverPose``); None when degenerate."""
    import cv2

    if len(kp_cur) < 8:
        return None
    a = np.ascontiguousarray(kp_cur, dtype=np.float64)
    b = np.ascontiguousarray(kp_sub, dtype=np.float64)
    E, mask = cv2.findEssentialMat(a, b, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=threshold_px)
    if E is None or E.shape != (3, 3) or mask is None:
        return None
    _, R, t, mask2 = cv2.recoverPose(E, a, b, K, mask=mask.copy())
    inl = (mask2.reshape(-1) > 0) if mask2 is not None else mask.reshape(-1) > 0
    return R, t.reshape(3), inl


def _bearings(kp: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit viewing rays [M x 3] (camera frame: x right, y down, z forward) of pixels [M x 2]."""
    x = (kp[:, 0] - K[0, 2]) / K[0, 0]
    y = (kp[:, 1] - K[1, 2]) / K[1, 1]
    r = np.stack([x, y, np.ones_like(x)], axis=1)
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def _yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation (camera frame) of a heading change ``yaw`` to the left: x_sub = R x_cur."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _residual_deg(ra: np.ndarray, rb: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angle (deg) between each rotated ray R ra_i and rb_i: the parallax the rotation leaves."""
    cosang = np.clip(np.einsum("ij,ij->i", ra @ R.T, rb), -1.0, 1.0)
    return np.degrees(np.arccos(cosang))


class ImageController:
    """Image-goal visual servoing from local-feature matches (see the module docstring).

    K: [3 x 3] intrinsics of the robot's camera (the rendered camera's, in px of the frames).
    min_matches: fewer inliers than this = no overlap (turn in place); arrive_parallax_deg /
    arrive_yaw_rad: stop when the derotated parallax and the heading error are below these;
    align_parallax_deg: below this parallax the robot is at the subgoal's place and only turns;
    stop_range_m: an obstacle closer than this (beyond the robot's radius) ahead stops it and
    turns it towards the freer side. commit_turn_rad: a subgoal farther to the side than this is
    turned to in place, in the direction chosen when the turn began, until a subgoal is within it
    again (status ``turn``; ``navigate.turn_commit_rad``, inf = off). The default, 2.5 rad (143 deg),
    commits only for subgoals behind the robot, where the sign of the estimated bearing flips between
    frames and would hold the robot in a two-step cycle of left and right turns; a 1 rad commitment
    kept it spinning (reports/navigation/README.md, second run).
    """

    def __init__(
        self,
        K: np.ndarray,
        max_speed_mps: float = 0.5,
        max_turn_radps: float = 1.5,
        min_matches: int = 15,
        arrive_parallax_deg: float = 1.5,
        arrive_yaw_rad: float = 0.12,
        align_parallax_deg: float = 3.0,
        robot_radius_m: float = 0.2,
        stop_range_m: float = 0.25,
        slow_range_m: float = 0.7,
        mnn_max_ratio: float = 1.0,
        rotation_tol_deg: float = 1.2,
        commit_turn_rad: float = 2.5,
    ) -> None:
        self.K = np.asarray(K, dtype=np.float64)
        self.max_v = float(max_speed_mps)
        self.max_w = float(max_turn_radps)
        self.min_matches = int(min_matches)
        self.arrive_parallax = float(arrive_parallax_deg)
        self.arrive_yaw = float(arrive_yaw_rad)
        self.align_parallax = float(align_parallax_deg)
        self.radius = float(robot_radius_m)
        self.stop_range = float(stop_range_m)
        self.slow_range = float(slow_range_m)
        self.ratio = float(mnn_max_ratio)
        # at least 1.5 px at the image centre (small test renders have coarse pixels)
        self.rotation_tol_deg = max(float(rotation_tol_deg), math.degrees(1.5 / self.K[0, 0]))
        self.commit_turn_rad = float(commit_turn_rad)
        self._search_sign = 1.0
        self._turn_sign = 0.0

    def reset(self) -> None:
        self._search_sign = 1.0
        self._turn_sign = 0.0

    def estimate(self, obs: Observation, target: Target) -> tuple[int, float, float, float]:
        """(inliers, bearing to the subgoal's centre, subgoal heading, parallax deg), robot frame,
        left positive; inliers 0 (and NaNs) when the views do not overlap."""
        from pipeline.mapping.matching import mnn_matches

        nan = float("nan")
        if len(obs.keypoints) < 8 or len(target.keypoints) < 8:
            return 0, nan, nan, nan
        m = mnn_matches(obs.descriptors, target.descriptors, max_ratio=self.ratio)
        if len(m) < self.min_matches:
            return len(m), nan, nan, nan
        a, b = obs.keypoints[m[:, 0]], target.keypoints[m[:, 1]]
        ra, rb = _bearings(a, self.K), _bearings(b, self.K)
        # 1. pure rotation about the vertical axis (same place, other heading): the azimuth of every
        #    ray shifts by the heading difference (an essential matrix is degenerate there); the
        #    heading with the most matches agreeing within the tolerance (a 1-D consensus)
        daz = np.arctan2(rb[:, 0], rb[:, 2]) - np.arctan2(ra[:, 0], ra[:, 2])
        daz = np.sort(np.arctan2(np.sin(daz), np.cos(daz)))
        tol = math.radians(self.rotation_tol_deg)
        hi = np.searchsorted(daz, daz + 2 * tol, side="right")
        k = int(np.argmax(hi - np.arange(len(daz))))
        yaw = float(np.median(daz[k : hi[k]]))
        res = _residual_deg(ra, rb, _yaw_matrix(yaw))
        rot_in = res < self.rotation_tol_deg
        # 2. general motion: essential matrix, direction to the subgoal camera's centre
        rel = relative_pose(a, b, self.K)
        n_in = int(rel[2].sum()) if rel is not None else 0
        if rot_in.sum() >= self.min_matches and rot_in.sum() >= 0.7 * n_in:
            return int(rot_in.sum()), yaw, yaw, float(np.median(res[rot_in]))
        if rel is None or n_in < self.min_matches:
            return n_in, nan, nan, nan
        R, t, inl = rel
        fwd = R.T @ np.array([0.0, 0.0, 1.0])
        heading = math.atan2(-fwd[0], fwd[2])  # subgoal camera's heading, left positive
        centre = -R.T @ t
        bearing = math.atan2(-centre[0], centre[2])  # direction to the subgoal camera's centre
        parallax = float(np.median(_residual_deg(ra[inl], rb[inl], R)))
        return n_in, bearing, heading, max(parallax, self.align_parallax)

    def act(self, obs: Observation, target: Target) -> Command:
        n, bearing, heading, parallax = self.estimate(obs, target)
        if not math.isfinite(bearing):
            return self._guard(obs, Command(0.0, self._search_sign * self.max_w * 0.6, "search", n))
        if parallax < self.align_parallax:
            # at the subgoal's place: turn to its heading, stop when the view matches
            if parallax < self.arrive_parallax and abs(heading) < self.arrive_yaw:
                return Command(0.0, 0.0, "arrived", n, heading, parallax)
            w = float(np.clip(1.5 * heading, -self.max_w, self.max_w))
            return Command(0.0, w, "align", n, heading, parallax)
        self._search_sign = 1.0 if bearing >= 0 else -1.0
        if abs(bearing) > self.commit_turn_rad:
            # far to the side or behind: turn in place, in the direction chosen when the turn began,
            # until a subgoal is ahead again (bearing estimates of a view beside or behind, and the
            # subgoal itself as the path's hand-over picks it, flip from one frame to the next and
            # would swing the robot back and forth)
            if self._turn_sign == 0.0:
                self._turn_sign = self._search_sign
            return Command(0.0, self._turn_sign * self.max_w, "turn", n, bearing, parallax)
        self._turn_sign = 0.0
        w = float(np.clip(1.5 * bearing, -self.max_w, self.max_w))
        v = self.max_v * max(0.0, math.cos(bearing)) ** 4 * min(1.0, parallax / (4.0 * self.align_parallax))
        return self._guard(obs, Command(v, w, "drive", n, bearing, parallax))

    def _guard(self, obs: Observation, cmd: Command) -> Command:
        """Obstacle handling from the forward range scan: stop and turn to the freer side when
        something is close ahead, slow down (and veer off) when it is nearer than slow_range_m."""
        if obs.ranges_m.size == 0 or cmd.v <= 0.0:
            return cmd
        free = obs.ranges_m - self.radius
        ahead = np.abs(obs.beam_rad) <= math.radians(25)
        front = float(free[ahead].min()) if ahead.any() else math.inf
        left = float(free[obs.beam_rad > 0].mean()) if (obs.beam_rad > 0).any() else math.inf
        right = float(free[obs.beam_rad < 0].mean()) if (obs.beam_rad < 0).any() else math.inf
        side = 1.0 if left >= right else -1.0
        if front < self.stop_range:
            return Command(0.0, side * self.max_w * 0.8, "blocked", cmd.matches, cmd.bearing_rad, cmd.parallax_deg)
        if front < self.slow_range:
            scale = (front - self.stop_range) / (self.slow_range - self.stop_range)
            w = float(np.clip(cmd.omega + side * 0.5 * (1.0 - scale), -self.max_w, self.max_w))
            return Command(cmd.v * scale, w, cmd.status, cmd.matches, cmd.bearing_rad, cmd.parallax_deg)
        return cmd


class PrivilegedController:
    """Privileged local controller: drive to the subgoal image's recorded pose along the free-space
    geodesic of the occupancy grid, knowing the robot's true pose; Gaussian noise (``noise_v``
    m/s, ``noise_w`` rad/s, standard deviations) on every command. The upper bound of BASS with a
    perfect local controller (formerly ``OracleController``).

    It reads the agent's occupancy grid (``clearance_m``, ``robot_radius_m``, ``origin_m``,
    ``resolution_m`` of :class:`pipeline.sim.rollout.Agent`), computes one geodesic distance field
    per goal cell (skimage MCP, cached) and steers towards the lowest-distance point on a circle of
    ``lookahead_m`` around the robot that it can reach in a straight line through free cells; when
    the arc it would drive for one control period (``step_s``, the navigation's ``dt_s``; at least
    half the look-ahead) leaves the free cells, it turns in place instead of driving (a blocked step
    leaves the robot where it was, heading included, so driving into a corner would repeat
    forever); at the goal it turns in place to the goal's heading.
    """

    def __init__(
        self,
        agent: Any,
        max_speed_mps: float = 0.5,
        max_turn_radps: float = 1.5,
        lookahead_m: float = 0.4,
        noise_v: float = 0.0,
        noise_w: float = 0.0,
        seed: int = 0,
        reached_m: float = 0.25,
        step_s: float = 0.5,
    ) -> None:
        self.agent = agent
        self.max_v = float(max_speed_mps)
        self.max_w = float(max_turn_radps)
        self.lookahead = float(lookahead_m)
        self.noise_v, self.noise_w = float(noise_v), float(noise_w)
        self.reached = float(reached_m)
        self.step_s = float(step_s)
        self.rng = np.random.default_rng(seed)
        self.free = np.asarray(agent.clearance_m) >= float(agent.robot_radius_m)
        self.origin = agent.origin_m
        self.res = float(agent.resolution_m)
        self._fields: dict[tuple[int, int], np.ndarray] = {}

    def reset(self) -> None:
        return None

    def cell(self, x: float, y: float) -> tuple[int, int] | None:
        c = math.floor((x - self.origin[0]) / self.res)
        r = math.floor((y - self.origin[1]) / self.res)
        if 0 <= r < self.free.shape[0] and 0 <= c < self.free.shape[1]:
            return r, c
        return None

    def _nearest_free(self, cell: tuple[int, int]) -> tuple[int, int]:
        if self.free[cell]:
            return cell
        rows, cols = np.nonzero(self.free)
        k = int(np.argmin((rows - cell[0]) ** 2 + (cols - cell[1]) ** 2))
        return int(rows[k]), int(cols[k])

    def field(self, x: float, y: float) -> np.ndarray:
        """Geodesic distance field [ny x nx] (m, inf where unreachable) to the free cell nearest (x, y)."""
        from skimage.graph import MCP_Geometric

        r = min(max(0, math.floor((y - self.origin[1]) / self.res)), self.free.shape[0] - 1)
        c = min(max(0, math.floor((x - self.origin[0]) / self.res)), self.free.shape[1] - 1)
        cell = self._nearest_free((r, c))
        if cell not in self._fields:
            cost = np.where(self.free, 1.0, np.inf)
            cum, _ = MCP_Geometric(cost, fully_connected=True).find_costs([cell])
            self._fields[cell] = cum * self.res
        return self._fields[cell]

    def distance(self, x: float, y: float, goal_x: float, goal_y: float) -> float:
        """Geodesic distance (m) between two floor positions; inf when unreachable."""
        cell = self.cell(x, y)
        if cell is None:
            return math.inf
        return float(self.field(goal_x, goal_y)[cell])

    def command(self, goal: tuple[float, float, float]) -> tuple[float, float, str]:
        """Noise-free (v m/s, omega rad/s, status) towards ``goal`` = (x, y, yaw)."""
        x, y, yaw = self.agent.pose
        gx, gy, gyaw = goal
        f = self.field(gx, gy)
        here = self.cell(x, y)
        d_here = float(f[here]) if here is not None else math.inf
        if d_here <= self.reached or math.hypot(gx - x, gy - y) <= self.reached:
            err = _wrap(gyaw - yaw)
            if abs(err) < 0.1:
                return 0.0, 0.0, "arrived"
            return 0.0, float(np.clip(2.0 * err, -self.max_w, self.max_w)), "align"
        best, heading = d_here, math.atan2(gy - y, gx - x)
        for a in np.linspace(-math.pi, math.pi, 24, endpoint=False):
            c = self.cell(x + self.lookahead * math.cos(a), y + self.lookahead * math.sin(a))
            # only points the robot can drive to in a straight line: a point beyond a wall's corner
            # is geodesically closer but steers the robot into the corner
            if c is not None and float(f[c]) < best and self._clear(x, y, a, self.lookahead):
                best, heading = float(f[c]), float(a)
        err = _wrap(heading - yaw)
        omega = float(np.clip(2.0 * err, -self.max_w, self.max_w))
        v = self.max_v * max(0.0, math.cos(err)) ** 2
        if v > 0.0 and not self._arc_clear(x, y, yaw, v, omega, max(v * self.step_s, 0.5 * self.lookahead)):
            v = 0.0  # the arc ahead is blocked: turn in place (a blocked step would not turn the robot either)
        return v, omega, "drive"

    def _arc_clear(self, x: float, y: float, yaw: float, v: float, omega: float, length: float) -> bool:
        """True when the first ``length`` m of the unicycle arc of (v, omega) from (x, y, yaw) stay in free cells."""
        k = omega / v  # curvature, 1/m
        for s in np.arange(0.5 * self.res, length + 1e-9, 0.5 * self.res):
            if abs(k) > 1e-9:
                px = x + (math.sin(yaw + k * s) - math.sin(yaw)) / k
                py = y - (math.cos(yaw + k * s) - math.cos(yaw)) / k
            else:
                px, py = x + s * math.cos(yaw), y + s * math.sin(yaw)
            c = self.cell(px, py)
            if c is None or not self.free[c]:
                return False
        return True

    def _clear(self, x: float, y: float, a: float, length: float) -> bool:
        """True when the straight segment of ``length`` m from (x, y) in direction ``a`` stays in free cells."""
        for s in np.arange(0.5 * self.res, length + 1e-9, 0.5 * self.res):
            c = self.cell(x + s * math.cos(a), y + s * math.sin(a))
            if c is None or not self.free[c]:
                return False
        return True

    def act(self, obs: Observation, target: Target) -> Command:
        if target.pose is None or not all(math.isfinite(c) for c in target.pose):
            return Command(0.0, self.max_w * 0.6, "search")
        v, w, status = self.command(target.pose)
        if status != "arrived" and (self.noise_v > 0 or self.noise_w > 0):
            v = float(np.clip(v + self.rng.normal(0.0, self.noise_v), 0.0, self.max_v)) if v > 0 else 0.0
            w = float(np.clip(w + self.rng.normal(0.0, self.noise_w), -self.max_w, self.max_w))
        return Command(v, w, status)
