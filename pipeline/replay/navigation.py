"""Closed-loop BASS navigation in a simulated world: episodes, the rollout loop and its metrics.

One step of an episode (``dt_s`` of robot time):

1. render the robot's view (``noise`` condition: the mapping +noise perturbation on it), extract
   its local features once: they give both the global descriptor (the map's VLAD vocabulary) and
   the local-feature matches of the image controller; read the forward range scan;
2. BASS (:class:`pipeline.replay.plan.BASSPlanner`): BPL update, deviation check, replan, subgoal
   ``P[k* + Delta]``;
3. the local controller (:mod:`pipeline.replay.control`) drives towards the subgoal image; when
   it has no overlap with that image (turning in place) it tries the nearer path vertices
   ``P[k* + Delta - 1] .. P[k* + 1]`` first; the subgoal ``v_g`` is the goal image itself;
4. the agent moves (unicycle, occupancy-grid collisions).

Look-around (``navigate.lookaround_hops`` > 0, off by default as in the paper): when a replan's path
is that many hops longer than the shortest plan of the episode so far, the robot first turns once in
place, the belief updated at every heading, and goes on as soon as a view gives a shorter plan
(:class:`LookAround`): the remedy for reaching a place facing away from the view it looks for.

The episode ends when the belief on the goal vertex exceeds ``success_prob`` (success when the
robot is then within ``success_radius_m`` geodesic of the goal pose, else 'stopped-away'); with
``confirm_goal_view`` (the default; the paper stops on the belief alone) the controller must agree:
while it still sees the goal image ahead and not yet reached (status drive or turn) the robot drives
on towards it, and the episode ends when it arrives or aligns there, or loses the view. With
``goal_lock`` (the default; not the paper's) a controller that reports ``align`` towards the goal
image (at its place, turning to its heading) keeps the goal as its target for up to one full turn,
whatever the plan says meanwhile, and the episode ends when it arrives there. It also ends when
no path exists for ``no_path_patience`` steps ('unreachable'), or at the step limit
(``step_factor`` x geodesic / (max speed x dt) + ``step_slack``).

Episodes (:func:`sample_episodes`, seeded): a start at a uniformly random free pose; a goal that
is a map image (its recorded pose) or, with probability ``novel_goal_fraction``, a novel render at
a free pose; geodesic start-goal distance in [min_start_goal_m, max_start_goal_m]. The start and
the goal must be in the same map component (the component of the map vertex geodesically nearest
to each); pairs the map splits are rejected and counted (a map-quality figure). Every
``kidnap_every``-th episode teleports the robot after ``kidnap_after`` of its nominal steps to a
random free pose in the goal's map component (kidnapped robot); its SPL reference is the path
travelled before the teleport plus the geodesic from the landing pose.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import (
    TABLES,
    DatasetLayout,
    RunLayout,
    fingerprint,
    read_json,
    read_table,
    write_json,
    write_table,
)
from pipeline.config import LocalizeConfig, NavigateConfig, config_hash, to_dict
from pipeline.errors import UserError
from pipeline.log import progress
from pipeline.replay.bpl import StepResult
from pipeline.replay.control import Command, ImageController, LocalController, Observation, PrivilegedController, Target
from pipeline.replay.plan import BASSPlanner, components

__all__ = [
    "EpisodeSpec",
    "LookAround",
    "OracleLocalizer",
    "beams",
    "main",
    "replay_stream",
    "run_episode",
    "sample_episodes",
    "step_limit",
    "turn_steps",
]

log = logging.getLogger(__name__)

BEAMS_DEG = (-60.0, -40.0, -25.0, -12.0, 0.0, 12.0, 25.0, 40.0, 60.0)  # forward range scan


def beams() -> np.ndarray:
    """Beam directions of the forward range scan, rad (robot frame, left positive)."""
    return np.radians(np.asarray(BEAMS_DEG))


@dataclass
class EpisodeSpec:
    """One sampled episode: start and goal poses (x, y, yaw), goal kind ('map' image or novel
    'render'), the goal's map vertex for a map goal (-1 otherwise), the start-goal geodesic, the
    step limit and an optional kidnap (step, pose; step -1 = none)."""

    episode: int
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    goal_kind: str
    goal_vertex: int
    geodesic_m: float
    max_steps: int
    kidnap_step: int = -1
    kidnap_pose: tuple[float, float, float] = (math.nan, math.nan, math.nan)


def step_limit(geodesic_m: float, cfg: NavigateConfig) -> int:
    """Steps allowed for a geodesic distance: step_factor x nominal steps + step_slack (capped)."""
    nominal = geodesic_m / max(cfg.max_speed_mps * cfg.dt_s, 1e-9)
    return int(min(cfg.max_steps, math.ceil(cfg.step_factor * nominal) + cfg.step_slack))


def run_episode(
    planner: BASSPlanner,
    agent: Any,
    controller: LocalController,
    sense: Callable[[], tuple[np.ndarray, Observation]],
    target_of: Callable[[int], Target],
    goal_target: Target,
    goal_descriptor: np.ndarray,
    spec: EpisodeSpec,
    distance: Callable[[float, float, float, float], float],
    cfg: NavigateConfig,
    vertex_pose: np.ndarray | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """One closed-loop BASS rollout from the agent's current pose (see the module docstring).

    sense: renders and describes the current view -> (global descriptor [D], Observation);
    target_of: map vertex -> its subgoal image; goal_target: the goal image; distance: geodesic
    (x0, y0, x1, y1) -> m; vertex_pose: [N x 3] recorded poses (only for the per-step
    localization error column). Returns the episode's metrics and one row per step.
    """
    planner.set_goal(goal_descriptor)
    controller.reset()
    rows: list[dict[str, Any]] = []
    length, collisions, steps, no_path = 0.0, 0, 0, 0
    reason, success = "step-limit", False
    pre_kidnap, ref = 0.0, spec.geodesic_m
    decision = None
    look = LookAround(cfg, controller.max_w)
    lock_left = 0  # goal lock: steps the goal stays the target after the controller aligned at its place
    lock_steps = turn_steps(controller.max_w, cfg.dt_s) + 2

    def move(cmd: Command) -> bool:
        """One control period of ``cmd``: collisions and path length counted; True when blocked."""
        nonlocal collisions, length
        px, py, _ = agent.pose
        blocked = agent.step(cmd.v, cmd.omega, cfg.dt_s)
        collisions += int(blocked)
        nx_, ny_, _ = agent.pose
        length += math.hypot(nx_ - px, ny_ - py)
        return blocked

    def stopped(d_goal: float) -> tuple[bool, str]:
        """The robot stops here: (success, reason) by the success radius."""
        ok = d_goal <= cfg.success_radius_m
        return ok, "success" if ok else "stopped-away"

    for step in range(spec.max_steps):
        t0 = time.perf_counter()
        desc, obs = sense()
        decision = planner.start(desc) if decision is None else planner.step(desc)
        x, y, yaw = agent.pose
        no_path = no_path + 1 if not planner.path else 0
        cmd, target_v = Command(0.0, 0.0, "idle"), decision.subgoal
        turning = look.update(decision, bool(planner.path)) and step != spec.kidnap_step
        d_goal = distance(x, y, spec.goal[0], spec.goal[1])
        row: dict[str, Any] = {"step": step, "x_m": x, "y_m": y, "yaw_rad": yaw}
        row.update(
            map_vertex=decision.map_vertex,
            subgoal=decision.subgoal,
            replanned=decision.replanned,
            reason=decision.reason,
            goal_prob=decision.goal_prob,
            goal_distance_m=d_goal,
            path_hops=len(decision.path) - 1,
            path=list(decision.path) if decision.replanned else [],
        )
        if vertex_pose is not None and np.isfinite(vertex_pose[decision.map_vertex]).all():
            p = vertex_pose[decision.map_vertex]
            row["loc_error_m"] = float(math.hypot(p[0] - x, p[1] - y))
        else:
            row["loc_error_m"] = math.nan
        steps = step + 1
        approach = None
        if decision.done and cfg.confirm_goal_view and planner.path:
            # the belief says "goal": the controller confirms it, going on while it still sees the
            # goal's view ahead and not yet reached (a view seen from a metre away looks alike)
            approach = controller.act(obs, goal_target)
            if approach.status not in ("drive", "turn"):
                approach = None
        if decision.done and approach is None:
            success, reason = stopped(d_goal)
            rows.append(_finish_row(row, cmd, target_v, False, t0))
            break
        if no_path >= cfg.no_path_patience:
            reason = "unreachable"
            rows.append(_finish_row(row, cmd, target_v, False, t0))
            break
        collided = False
        if step == spec.kidnap_step:
            pre_kidnap = length
            agent.kidnap(*spec.kidnap_pose)
            kx, ky, _ = spec.kidnap_pose
            ref = pre_kidnap + distance(kx, ky, spec.goal[0], spec.goal[1])
            cmd = Command(0.0, 0.0, "kidnapped")
            look.reset()
        elif lock_left > 0 and planner.path:  # at the goal's place: finish turning to its view
            lock_left -= 1
            cmd, target_v = controller.act(obs, goal_target), planner.goal
            if cmd.status == "arrived":
                success, reason = stopped(d_goal)
                rows.append(_finish_row(row, cmd, target_v, False, t0))
                break
            if cmd.status in ("search", "drive"):
                lock_left = 0  # lost the goal's view, or no longer at its place: the plan leads again
            collided = move(cmd)
        elif approach is not None:  # confirming the goal: drive on to its view
            cmd, target_v = approach, planner.goal
            collided = move(cmd)
        elif turning:  # look around: one turn in place, the belief updated at every heading
            cmd = Command(0.0, look.omega, "look-around")
            collided = move(cmd)
        elif planner.path:
            cmd, target_v = _command(planner, decision, controller, obs, target_of, goal_target)
            if cfg.goal_lock and target_v == planner.goal and cmd.status == "align":
                lock_left = lock_steps  # at the goal's place: a replan must not take the robot away now
            if cfg.stop_at_goal_view and target_v == planner.goal and cmd.status == "arrived":
                success, reason = stopped(d_goal)  # the controller sees the goal image's view
                rows.append(_finish_row(row, cmd, target_v, False, t0))
                break
            collided = move(cmd)
        else:  # no plan yet (start vertex in another component): look around
            cmd = Command(0.0, controller.max_w * 0.6, "no-path")
            agent.step(cmd.v, cmd.omega, cfg.dt_s)
        rows.append(_finish_row(row, cmd, target_v, collided, t0))
    spl = float(success) * (ref / max(length, ref) if ref > 0 and math.isfinite(ref) else 1.0)
    x, y, _ = agent.pose
    episode = {
        "success": bool(success),
        "reason": reason,
        "spl": spl,
        "path_length_m": length,
        "geodesic_m": spec.geodesic_m,
        "final_goal_distance_m": distance(x, y, spec.goal[0], spec.goal[1]),
        "collisions": collisions,
        "replans": planner.replans,
        "steps": steps,
        "max_steps": spec.max_steps,
        "goal_vertex": planner.goal,
        "kidnapped": spec.kidnap_step >= 0,
        "lookarounds": look.count,
        "step_s_mean": float(np.mean([r["step_s"] for r in rows])) if rows else math.nan,
    }
    return episode, rows


def turn_steps(max_w: float, dt_s: float) -> int:
    """Control periods of one full turn in place at ``max_w`` rad/s."""
    return math.ceil(2 * math.pi / max(1e-9, abs(max_w) * dt_s))


class LookAround:
    """Turn round at a place whose views the robot no longer sees (``navigate.lookaround_hops``).

    Two views of one place facing opposite ways share no content, so an image graph has no edge
    between them: a robot that reaches the goal's place facing away is localized on a view whose
    plan runs round a loop, and drives away from the goal it reached. When a replan's path is
    ``lookaround_hops`` or more hops longer than the shortest plan of the episode so far, the robot
    turns once in place (``ceil(2 pi / (max_turn x dt))`` steps), updating the belief at every
    heading; it stops turning as soon as a replan gives a path shorter than the one that started the
    turn. At most ``lookaround_max`` turns per episode; a kidnap resets the record. Only what the
    robot observes (its own plan) starts a turn: no pose is used.
    """

    def __init__(self, cfg: NavigateConfig, max_w: float) -> None:
        self.margin = int(cfg.lookaround_hops)
        self.limit = int(cfg.lookaround_max)
        self.omega = float(max_w)
        self.turn_steps = turn_steps(max_w, cfg.dt_s)
        self.count = 0
        self.reset()

    def reset(self) -> None:
        self.best = math.inf  # fewest hops of any plan this episode (since the last kidnap)
        self.left = 0  # steps of the current turn still to go
        self.trigger = math.inf  # hops of the plan that started the current turn

    def update(self, decision: Any, has_path: bool) -> bool:
        """True when this step turns in place."""
        if self.margin <= 0 or not has_path:
            return False
        hops = len(decision.path) - 1
        if self.left > 0:
            if decision.replanned and hops < self.trigger:
                self.left = 0  # a view with a shorter plan: go on from here
                self.best = min(self.best, hops)
                return False
            self.left -= 1
            return True
        if decision.replanned:
            if hops >= self.best + self.margin and self.count < self.limit:
                self.count += 1
                self.trigger = hops
                self.left = self.turn_steps - 1
                return True
            self.best = min(self.best, hops)
        return False


def _finish_row(row: dict[str, Any], cmd: Command, target_v: int, collided: bool, t0: float) -> dict[str, Any]:
    row.update(
        target=target_v,
        status=cmd.status,
        matches=cmd.matches,
        bearing_rad=cmd.bearing_rad,
        parallax_deg=cmd.parallax_deg,
        v_mps=cmd.v,
        omega_radps=cmd.omega,
        collided=collided,
        step_s=time.perf_counter() - t0,
    )
    return row


def _command(
    planner: BASSPlanner,
    decision: Any,
    controller: LocalController,
    obs: Observation,
    target_of: Callable[[int], Target],
    goal_target: Target,
) -> tuple[Command, int]:
    """The controller's command towards the subgoal; with no overlap, towards the nearer path
    vertices (down to the one after the robot's); an intermediate subgoal already reached hands
    over to the next vertex of the path."""
    path = planner.path
    sub = decision.subgoal
    k_sub = path.index(sub) if sub in path else len(path) - 1
    k_here = max(0, k_sub - planner.cfg.lookahead)
    tried: Command | None = None
    order = list(range(k_sub, k_here, -1)) or [k_sub]
    for k in order:
        v = path[k]
        tgt = goal_target if v == planner.goal else target_of(v)
        cmd = controller.act(obs, tgt)
        if cmd.status == "arrived" and v != planner.goal and k + 1 < len(path):
            nv = path[k + 1]
            cmd = controller.act(obs, goal_target if nv == planner.goal else target_of(nv))
            v = nv
        if cmd.status != "search":
            return cmd, v
        tried = tried or cmd
    assert tried is not None
    return tried, sub


# ------------------------------------------------------------------------------ simulated worlds
class _Sensor:
    """The robot's camera + range scan in a world, described with a map's features (one local
    feature extraction per frame gives the VLAD descriptor and the controller's matches)."""

    def __init__(self, run: RunLayout, agent: Any, condition: str, seed: int) -> None:
        from pipeline.config import Encoder
        from pipeline.mapping.descriptors.encode import run_build_config, vocabulary_key
        from pipeline.mapping.descriptors.vlad import Vocabulary

        self.cfg = run_build_config(run)
        if self.cfg.descriptors.encoder != Encoder.VLAD:
            raise UserError(
                run.descriptors, "navigation needs a VLAD map (local features give the controller's matches)"
            )
        self.vocabulary = Vocabulary.load(run.vocabulary, vocabulary_key(self.cfg))
        if self.vocabulary is None:
            raise UserError(run.vocabulary, "missing or fitted for other settings: run 'build' to (re)create it")
        if condition not in ("clean", "noise"):
            raise UserError("navigate.condition", f"unknown condition '{condition}' (clean, noise)")
        self.agent = agent
        self.condition = condition
        self.rng = np.random.default_rng([seed, 77])
        self.beams = beams()

    def describe(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(global descriptor [D], keypoints [M x 2] px of ``rgb``, local descriptors [M x d])."""
        from pipeline.mapping.features.extract import extract
        from pipeline.mapping.features.image import resize_long_side

        small = resize_long_side(rgb, self.cfg.features.resize_long_side)
        kp, _, desc = extract(self.cfg.features, small)
        kp = kp * (max(rgb.shape[:2]) / max(small.shape[:2]))
        return self.vocabulary.encode(desc), kp, desc

    def __call__(self) -> tuple[np.ndarray, Observation]:
        rgb = self.agent.observe()
        if self.condition == "noise":
            from pipeline.sim.perturb import mapping_noise

            rgb = mapping_noise(rgb, self.rng)
        g, kp, desc = self.describe(rgb)
        obs = Observation(kp, desc, self.agent.ranges(self.beams), self.beams, self.agent.pose)
        return g, obs


class OracleLocalizer:
    """The ``oracle`` localizer of ``navigate.localizer`` (a bound, not a method): the belief is all
    on the map vertex nearest to the robot's true position among those whose recorded heading is
    within 90 degrees of the robot's (the nearest of all when none is). It isolates BASS and the
    controller from localization errors."""

    def __init__(self, poses: np.ndarray, agent: Any) -> None:
        self.poses = np.asarray(poses, dtype=np.float64)
        self.known = np.isfinite(self.poses).all(axis=1)
        if not self.known.any():
            raise UserError("navigate.localizer", "oracle needs the map vertices' recorded poses; none is known")
        self.agent = agent

    def reset(self, belief: np.ndarray | None = None) -> None:
        pass

    def update(self, descriptor: np.ndarray) -> StepResult:
        x, y, yaw = self.agent.pose
        d = np.hypot(self.poses[:, 0] - x, self.poses[:, 1] - y)
        d[~self.known] = np.inf
        facing = np.cos(self.poses[:, 2] - yaw) >= 0.0
        v = int(np.argmin(np.where(facing, d, np.inf))) if (facing & self.known).any() else int(np.argmin(d))
        belief = np.zeros(len(self.poses))
        belief[v] = 1.0
        return StepResult(v, 1.0, 0.0, 0.0, np.array([v] * min(5, len(belief))), belief)


class _MapTargets:
    """Subgoal images of a map: stored local features (px of the original image) and poses."""

    def __init__(self, run: RunLayout, md: Any, cfg: Any, poses: np.ndarray) -> None:
        from pipeline.mapping.features.store import open_store

        imgs = read_table(run.images, "images", columns=["image_id", "sha256"]).to_pydict()
        self.sha = dict(zip(imgs["image_id"], imgs["sha256"]))
        self.store = open_store(cfg, run)
        self.ids = md.vertex_ids
        self.poses = poses
        self._cache: dict[int, Target] = {}

    def __call__(self, v: int) -> Target:
        if v not in self._cache:
            f = self.store.read(self.sha[int(self.ids[v])])
            kp = f.keypoints / f.scale if len(f) else np.zeros((0, 2), np.float32)
            pose = tuple(float(c) for c in self.poses[v])
            self._cache[v] = Target(kp, f.descriptors, pose, v)  # type: ignore[arg-type]
        return self._cache[v]


def _vertex_poses(md: Any, world: DatasetLayout) -> np.ndarray:
    """Recorded (x, y, yaw) [N x 3] of every map vertex, joined by image path (NaN when unknown)."""
    imgs = read_table(md.run.images, "images", columns=["image_id", "path"]).to_pydict()
    dimg = read_table(world.images, "dataset_images").to_pydict()
    pose_of = {f: (x, y, w) for f, x, y, w in zip(dimg["file"], dimg["x_m"], dimg["y_m"], dimg["yaw_rad"])}
    path_of = dict(zip(imgs["image_id"], imgs["path"]))
    out = np.full((md.n, 3), np.nan)
    for k, v in enumerate(md.vertex_ids.tolist()):
        p = pose_of.get(path_of.get(v, ""))
        if p is not None:
            out[k] = [np.nan if c is None else c for c in p]
    return out


def intrinsics(world: DatasetLayout) -> np.ndarray:
    """K [3 x 3] of the world's rendered camera (camera.json, px)."""
    cam = read_json(world.camera_json)
    return np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]])


def sample_episodes(
    n: int,
    agent: Any,
    geo: PrivilegedController,
    poses: np.ndarray,
    label: np.ndarray,
    cfg: NavigateConfig,
    max_tries: int = 200,
) -> tuple[list[EpisodeSpec], dict[str, int]]:
    """``n`` seeded episodes (see the module docstring) and the rejection counts:
    'split' (start and goal in different map components), 'distance' (geodesic outside the
    range), 'unreachable' (no free-space path)."""
    rng = np.random.default_rng(cfg.seed)
    free_r, free_c = np.nonzero(geo.free)
    known = np.flatnonzero(np.isfinite(poses).all(axis=1))
    known = np.array([v for v in known if not agent.collides(float(poses[v, 0]), float(poses[v, 1]))], dtype=np.int64)
    rejected = {"split": 0, "distance": 0, "unreachable": 0}

    def free_pose() -> tuple[float, float, float]:
        k = int(rng.integers(len(free_r)))
        x = geo.origin[0] + (free_c[k] + 0.5) * geo.res
        y = geo.origin[1] + (free_r[k] + 0.5) * geo.res
        return float(x), float(y), float(rng.uniform(-math.pi, math.pi))

    def nearest_vertex(x: float, y: float) -> int:
        f = geo.field(x, y)
        best, arg = math.inf, -1
        for v in known:
            c = geo.cell(float(poses[v, 0]), float(poses[v, 1]))
            if c is not None and f[c] < best:
                best, arg = float(f[c]), int(v)
        return arg

    out: list[EpisodeSpec] = []
    for e in range(n):
        for _ in range(max_tries):
            start = free_pose()
            if rng.uniform() < cfg.novel_goal_fraction:
                goal, kind, gv = free_pose(), "render", -1
            else:
                gv = int(rng.choice(known))
                goal, kind = (float(poses[gv, 0]), float(poses[gv, 1]), float(poses[gv, 2])), "map"
            d = geo.distance(start[0], start[1], goal[0], goal[1])
            if not math.isfinite(d):
                rejected["unreachable"] += 1
                continue
            if not cfg.min_start_goal_m <= d <= cfg.max_start_goal_m:
                rejected["distance"] += 1
                continue
            g_comp = label[gv if gv >= 0 else nearest_vertex(goal[0], goal[1])]
            if label[nearest_vertex(start[0], start[1])] != g_comp:
                rejected["split"] += 1
                continue
            limit = step_limit(d, cfg)
            spec = EpisodeSpec(e, start, goal, kind, gv, d, limit)
            if cfg.kidnap_every > 0 and e % cfg.kidnap_every == cfg.kidnap_every - 1:
                for _ in range(max_tries):
                    kp = free_pose()
                    dk = geo.distance(kp[0], kp[1], goal[0], goal[1])
                    comp_ok = label[nearest_vertex(kp[0], kp[1])] == g_comp
                    if math.isfinite(dk) and cfg.min_start_goal_m <= dk <= cfg.max_start_goal_m and comp_ok:
                        nominal = d / (cfg.max_speed_mps * cfg.dt_s)
                        spec.kidnap_step = max(1, int(cfg.kidnap_after * nominal))
                        spec.kidnap_pose = kp
                        spec.max_steps = min(cfg.max_steps, spec.kidnap_step + step_limit(dk, cfg))
                        break
            out.append(spec)
            break
        else:
            raise UserError("navigate", f"no valid start/goal pair in {max_tries} draws (map too split?)")
    return out, rejected


def _check_scene(md: Any, poses: np.ndarray, world: DatasetLayout) -> None:
    known = int(np.isfinite(poses).all(axis=1).sum())
    if known < max(2, md.n // 2):
        raise UserError(
            world.root, f"only {known} of the map's {md.n} images are images of this world: map and world differ"
        )


def main(
    cfg: NavigateConfig,
    loc_cfg: LocalizeConfig,
    run: RunLayout,
    world: DatasetLayout,
    episodes: int,
    out_dir: Path | None = None,
    goal_image: Path | None = None,
) -> Path:
    """Simulated BASS rollouts in ``world`` on the map of ``run``.

    Writes OUT/episodes.parquet, OUT/trajectories.parquet and OUT/summary.json (SR, SPL,
    collisions, replans, rejected pairs; OUT defaults to RUN/navigation). ``goal_image``: every
    episode's goal is that image file (its pose unknown: success is then judged by the belief only,
    not a benchmark mode).
    """
    from pipeline.replay.baselines import make_localizer, method_config
    from pipeline.replay.mapdata import load_map
    from pipeline.sim.rollout import Agent

    if episodes < 1:
        raise UserError("--episodes", "must be >= 1")
    if goal_image is not None and not Path(goal_image).is_file():
        raise UserError(goal_image, "goal image not found")
    if not world.occupancy.is_file():
        raise UserError(world.occupancy, "missing: navigation needs a simulated world")
    if cfg.controller not in ("image", "privileged"):
        raise UserError("navigate.controller", f"unknown controller '{cfg.controller}' (image, privileged)")
    if cfg.localizer not in ("bpl", "vpr", "oracle"):
        raise UserError("navigate.localizer", f"unknown localizer '{cfg.localizer}' (bpl, vpr, oracle)")
    md = load_map(run)
    poses = _vertex_poses(md, world)
    _check_scene(md, poses, world)
    agent = Agent.from_dataset(world, robot_radius_m=cfg.robot_radius_m)
    sensor = _Sensor(run, agent, cfg.condition, cfg.seed)
    if sensor.vocabulary.dim != md.descriptors.shape[1]:
        raise UserError(
            run.descriptors, f"descriptors have {md.descriptors.shape[1]} dims, the encoder {sensor.vocabulary.dim}"
        )
    geo = PrivilegedController(
        agent,
        cfg.max_speed_mps,
        cfg.max_turn_radps,
        noise_v=cfg.control_noise_v,
        noise_w=cfg.control_noise_w,
        seed=cfg.seed,
        step_s=cfg.dt_s,
    )
    controller: LocalController
    if cfg.controller == "image":
        controller = ImageController(
            intrinsics(world),
            cfg.max_speed_mps,
            cfg.max_turn_radps,
            min_matches=cfg.min_matches,
            robot_radius_m=cfg.robot_radius_m,
            commit_turn_rad=cfg.turn_commit_rad if cfg.turn_commit_rad > 0 else math.inf,
        )
    else:
        controller = geo
    loc = method_config("bpl" if cfg.localizer == "oracle" else cfg.localizer, loc_cfg)
    localizer = OracleLocalizer(poses, agent) if cfg.localizer == "oracle" else make_localizer(cfg.localizer, loc, md)
    planner = BASSPlanner(md, localizer, cfg)
    label = components(planner.adj)
    targets = _MapTargets(run, md, sensor.cfg, poses)
    specs, rejected = sample_episodes(episodes, agent, geo, poses, label, cfg)
    fixed_goal = None
    if goal_image is not None:
        from pipeline.replay.queries import read_rgb

        fixed_goal = read_rgb(Path(goal_image))

    ep_rows: dict[str, list] = {c: [] for c in TABLES["episodes"].names}
    traj: dict[str, list] = {c: [] for c in TABLES["trajectories"].names}
    t_all = time.perf_counter()
    out = (out_dir or run.navigation_dir) / "episodes.parquet"
    for spec in progress(specs, desc=f"navigate {cfg.controller}", total=len(specs), unit="episode"):
        agent.reset(*spec.goal)
        goal_rgb = fixed_goal if fixed_goal is not None else agent.observe()
        g_desc, g_kp, g_loc = sensor.describe(goal_rgb)
        goal_target = Target(g_kp, g_loc, spec.goal, spec.goal_vertex)
        agent.reset(*spec.start)
        result, rows = run_episode(
            planner, agent, controller, sensor, targets, goal_target, g_desc, spec, geo.distance, cfg, poses
        )
        rec = {**asdict(spec), **result}
        for c in ep_rows:
            if c in ("start_x_m", "start_y_m", "start_yaw_rad"):
                ep_rows[c].append(spec.start[("start_x_m", "start_y_m", "start_yaw_rad").index(c)])
            elif c in ("goal_x_m", "goal_y_m", "goal_yaw_rad"):
                ep_rows[c].append(spec.goal[("goal_x_m", "goal_y_m", "goal_yaw_rad").index(c)])
            elif c == "goal_image":
                ep_rows[c].append(int(md.vertex_ids[result["goal_vertex"]]))
            elif c == "goal_is_true_vertex":
                ep_rows[c].append(spec.goal_vertex < 0 or spec.goal_vertex == result["goal_vertex"])
            else:
                ep_rows[c].append(rec[c])
        for r in rows:
            traj["episode"].append(spec.episode)
            for c in traj:
                if c == "episode":
                    continue
                val = r[c]
                if c in ("map_vertex", "subgoal", "target"):
                    val = int(md.vertex_ids[val])
                elif c == "path":
                    val = [int(md.vertex_ids[v]) for v in val]
                traj[c].append(val)
        log.info(
            "episode %d (%s goal%s): %s, SPL %.2f, %d steps, %d replans, %d collisions",
            spec.episode,
            spec.goal_kind,
            ", kidnapped" if spec.kidnap_step >= 0 else "",
            result["reason"],
            result["spl"],
            result["steps"],
            result["replans"],
            result["collisions"],
        )
        # written after every episode: a run stopped early keeps the episodes it finished
        wall = time.perf_counter() - t_all
        out = _write(out_dir or run.navigation_dir, ep_rows, traj, cfg, loc_cfg, episodes, md, world)
        summary = summarize(ep_rows, traj)
        summary.update(
            {
                "world": str(world.root),
                "run": str(run.root),
                "rejected_pairs": rejected,
                "accepted_pairs": len(specs),
                "map_components": int(label.max() + 1) if label.size else 0,
                "wall_s": wall,
                "controller": cfg.controller,
                "navigate": to_dict(cfg),
                "localize": to_dict(loc),
            }
        )
        write_json(out.parent / "summary.json", summary, config_hash=config_hash(cfg, loc_cfg, episodes))
    return out


def _write(
    out_dir: Path,
    ep_rows: dict[str, list],
    traj: dict[str, list],
    cfg: NavigateConfig,
    loc_cfg: LocalizeConfig,
    episodes: int,
    md: Any,
    world: DatasetLayout,
) -> Path:
    chash = config_hash(cfg, loc_cfg, episodes)
    fp = fingerprint(md.edges_fp, md.descriptors_fp, str(world.root))
    out = out_dir / "episodes.parquet"
    write_table(out, "episodes", ep_rows, config_hash=chash, input_fingerprint=fp)
    write_table(out_dir / "trajectories.parquet", "trajectories", traj, config_hash=chash, input_fingerprint=fp)
    return out


def summarize(ep: dict[str, list], traj: dict[str, list]) -> dict[str, Any]:
    """SR, SPL, collisions, replans, steps and time per step of a set of episodes."""
    s = np.asarray(ep["success"], bool)
    return {
        "episodes": int(s.size),
        "success_rate": float(s.mean()) if s.size else math.nan,
        "spl": float(np.mean(ep["spl"])) if s.size else math.nan,
        "collisions_mean": float(np.mean(ep["collisions"])) if s.size else math.nan,
        "replans_mean": float(np.mean(ep["replans"])) if s.size else math.nan,
        "steps_mean": float(np.mean(ep["steps"])) if s.size else math.nan,
        "step_s_mean": float(np.mean(traj["step_s"])) if traj["step_s"] else math.nan,
        "lookaround_steps_mean": float(sum(st == "look-around" for st in traj["status"]) / s.size)
        if s.size
        else math.nan,
        "reasons": {r: int(sum(1 for x in ep["reason"] if x == r)) for r in sorted(set(ep["reason"]))},
    }


def replay_stream(
    cfg: NavigateConfig, loc_cfg: LocalizeConfig, run: RunLayout, stream_dir: Path, goal_image: Path, out: Path | None
) -> Path:
    """BASS on a recorded stream (no control): at every frame, the MAP vertex, the subgoal BASS
    would drive to, whether (and why) it would replan, the belief on the goal and the plan's length,
    written as table ``bass_replay`` (default RUN/navigation/<stream>-bass.parquet)."""
    from pipeline.mapping.descriptors import QueryEncoder
    from pipeline.replay.baselines import make_localizer, method_config
    from pipeline.replay.driver import read_stream
    from pipeline.replay.mapdata import load_map
    from pipeline.replay.queries import query_descriptors, read_rgb

    if not Path(goal_image).is_file():
        raise UserError(goal_image, "goal image not found")
    if cfg.localizer == "oracle":
        raise UserError("navigate.localizer", "oracle needs a simulated robot's true pose, not a recorded stream")
    md = load_map(run)
    frames = read_stream(Path(stream_dir))
    files = frames["file"]
    q = query_descriptors(md, Path(stream_dir), len(files), files, "clean", 0)
    loc = method_config(cfg.localizer, loc_cfg)
    planner = BASSPlanner(md, make_localizer(cfg.localizer, loc, md), cfg)
    planner.set_goal(QueryEncoder(run).encode(read_rgb(Path(goal_image))))
    cols: dict[str, list] = {c: [] for c in TABLES["bass_replay"].names}
    d = None
    for k in progress(range(len(files)), desc="bass replay", total=len(files), unit="frame"):
        d = planner.start(q[k]) if d is None else planner.step(q[k])
        row = {
            "frame": k,
            "map_vertex": int(md.vertex_ids[d.map_vertex]),
            "subgoal": int(md.vertex_ids[d.subgoal]),
            "replanned": d.replanned,
            "reason": d.reason,
            "goal_prob": d.goal_prob,
            "on_path_mass": d.on_path_mass,
            "path_hops": len(d.path) - 1,
            "done": d.done,
        }
        for c in cols:
            cols[c].append(row[c])
    out = out or run.navigation_dir / f"{Path(stream_dir).name}-bass.parquet"
    write_table(
        out,
        "bass_replay",
        cols,
        config_hash=config_hash(cfg, loc_cfg),
        input_fingerprint=fingerprint(md.edges_fp, md.descriptors_fp, str(stream_dir), str(goal_image)),
        extra={"goal_image": str(goal_image), "goal_vertex": int(md.vertex_ids[planner.goal])},
    )
    log.info("bass replay: %d frames, %d replans -> %s", len(files), planner.replans, out)
    return out
