"""Procedural, seeded building generators: homes and commercial spaces.

A world is a set of axis-aligned rectangular *rooms* (corridors and halls are rooms too) that
tile the building footprint, plus axis-aligned *boxes*: walls between rooms (with doors, wide
openings or no wall at all), floors, ceilings, furniture, pillars, pictures and shop signs.
Everything is in the world frame: x, y in metres on the floor plane, z up, floor at z = 0.

Families and size classes
-------------------------
``home-K``: a living room along one side, one or two corridors with rooms on both sides
(kitchen, bath, bedrooms, office, ...), doors to the corridor, some doors between neighbouring
rooms (loops), furniture against the walls, tables with legs, kitchen/bath clutter on counters,
pictures on the walls. ``commercial-K``: a ring of wide corridors (a loop), rows of identical
offices sharing one texture set and the same posters (aliasing on purpose), shops with wide
fronts and signs, and a hall with a grid of pillars.

``K % 5`` picks the size class (how many rooms); ``K`` in 0..4 with the default seed are the ten
benchmark worlds. Any other seed gives an unseen layout of the same family and size class.
``scale`` (< 1 for small test worlds) shrinks the *number* of rooms, never the room sizes, so a
small world is still walkable by a 0.2 m robot.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.errors import UserError

__all__ = [
    "WALL_THICKNESS_M",
    "Box",
    "Room",
    "TextureSpec",
    "World",
    "default_seed",
    "default_units",
    "generate",
    "nearest_rect",
    "parse_scene",
    "wrap_angle",
]

WALL_THICKNESS_M = 0.12  # interior and exterior walls, m
DOOR_HEIGHT_M = 2.05  # top of door openings (a lintel above), m

# faces of a box, in this order: -x, +x, -y, +y, -z, +z
FACES = ("-x", "+x", "-y", "+y", "-z", "+z")


@dataclass(frozen=True)
class TextureSpec:
    """How to draw a texture: a procedural material (kind, seed) or a photograph (kind='photo')."""

    kind: str
    seed: int = 0
    photo: str = ""

    @property
    def name(self) -> str:
        return f"photo-{self.photo}" if self.kind == "photo" else f"{self.kind}-{self.seed}"


@dataclass
class Room:
    """A rectangle of the floor plan ``[x0, x1] x [y0, y1]`` (m) with its materials and its light."""

    room_id: int
    kind: str  # corridor, hall, living, kitchen, bath, bedroom, office, shop, connector, ...
    x0: float
    y0: float
    x1: float
    y1: float
    wall_tex: int = 0
    floor_tex: int = 0
    ceiling_tex: int = 0
    texture_set: int = 0  # rooms with the same set share wall/floor materials (aliasing when > 1 room)
    light_xyz: tuple[float, float, float] = (0.0, 0.0, 2.2)  # point light position, m
    light_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)  # light colour (linear gain)
    light_power: float = 1.0  # light intensity factor
    ambient: float = 0.35  # ambient term of the room

    @property
    def cx(self) -> float:
        return 0.5 * (self.x0 + self.x1)

    @property
    def cy(self) -> float:
        return 0.5 * (self.y0 + self.y1)

    @property
    def w(self) -> float:
        return self.x1 - self.x0

    @property
    def h(self) -> float:
        return self.y1 - self.y0


@dataclass
class Box:
    """An axis-aligned box ``lo..hi`` (m) with one texture per face (order -x,+x,-y,+y,-z,+z).

    ``uv_m`` is the size of one texture repeat in metres. ``picture_face`` >= 0 maps that face's
    texture once over the face (pictures, signs), upright as seen from the front.
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    tex: tuple[int, int, int, int, int, int]
    uv_m: float = 1.0
    kind: str = "furniture"  # wall, floor, ceiling, furniture, pillar, picture, lintel
    picture_face: int = -1


@dataclass
class World:
    """A generated building: rooms, boxes and the textures they reference."""

    name: str
    family: str
    size_class: int
    seed: int
    scale: float
    wall_height_m: float
    rooms: list[Room] = field(default_factory=list)
    boxes: list[Box] = field(default_factory=list)
    textures: list[TextureSpec] = field(default_factory=list)
    openings: list[dict[str, Any]] = field(default_factory=list)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """Footprint ``(x0, y0, x1, y1)`` of the building, m."""
        return (
            min(r.x0 for r in self.rooms),
            min(r.y0 for r in self.rooms),
            max(r.x1 for r in self.rooms),
            max(r.y1 for r in self.rooms),
        )

    def aliasing_sets(self) -> set[int]:
        """Texture sets used by more than one room (the aliasing zones)."""
        counts: dict[int, int] = {}
        for r in self.rooms:
            if r.kind in ("corridor", "connector"):
                continue
            counts[r.texture_set] = counts.get(r.texture_set, 0) + 1
        return {k for k, v in counts.items() if v > 1}

    def to_json(self) -> dict[str, Any]:
        """Plain description of the world (rooms, lights, textures) for world.json."""
        return {
            "scene": self.name,
            "family": self.family,
            "size_class": self.size_class,
            "seed": self.seed,
            "scale": self.scale,
            "wall_height_m": self.wall_height_m,
            "bounds_m": list(self.bounds),
            "rooms": [
                {
                    "room_id": r.room_id,
                    "kind": r.kind,
                    "rect_m": [r.x0, r.y0, r.x1, r.y1],
                    "wall_tex": r.wall_tex,
                    "floor_tex": r.floor_tex,
                    "ceiling_tex": r.ceiling_tex,
                    "texture_set": r.texture_set,
                    "light_xyz_m": list(r.light_xyz),
                    "light_rgb": list(r.light_rgb),
                    "light_power": r.light_power,
                    "ambient": r.ambient,
                }
                for r in self.rooms
            ],
            "textures": [{"name": t.name, "kind": t.kind, "seed": t.seed, "photo": t.photo} for t in self.textures],
            "openings": self.openings,
        }


_SCENE_RE = re.compile(r"^(home|commercial)-(\d+)$")


def parse_scene(scene: str) -> tuple[str, int]:
    """``'home-3'`` -> ``('home', 3)``; anything else raises UserError."""
    m = _SCENE_RE.match(scene or "")
    if not m:
        raise UserError("--scene", f"unknown scene '{scene}' (expected home-K or commercial-K, K >= 0)")
    return m.group(1), int(m.group(2))


def default_seed(family: str, k: int) -> int:
    """The benchmark seed of a scene (home-K -> 1000 + K, commercial-K -> 2000 + K)."""
    return (1000 if family == "home" else 2000) + k


# ----------------------------------------------------------------------------------------------
# helpers shared by both families


class _Builder:
    """Collects rooms, textures and boxes while a layout is generated."""

    def __init__(self, rng: np.random.Generator, wall_height: float) -> None:
        self.rng = rng
        self.H = wall_height
        self.rooms: list[Room] = []
        self.boxes: list[Box] = []
        self.textures: list[TextureSpec] = []
        self._tex_index: dict[str, int] = {}
        self.links: dict[tuple[int, int], str] = {}  # (a, b) -> 'door' | 'wide' | 'open'
        self.openings: list[dict[str, Any]] = []
        self.wall_spans: dict[int, list[tuple[str, float, float, float]]] = {}
        self.sets = 0

    # textures ---------------------------------------------------------------------------------
    def tex(self, spec: TextureSpec) -> int:
        if spec.name not in self._tex_index:
            self._tex_index[spec.name] = len(self.textures)
            self.textures.append(spec)
        return self._tex_index[spec.name]

    def material(self, kinds: tuple[str, ...]) -> int:
        kind = kinds[int(self.rng.integers(len(kinds)))]
        return self.tex(TextureSpec(kind, int(self.rng.integers(1 << 30))))

    def photo(self, names: tuple[str, ...] | None = None) -> int:
        from pipeline.sim.textures import PHOTO_NAMES

        pool = names or PHOTO_NAMES
        return self.tex(TextureSpec("photo", 0, pool[int(self.rng.integers(len(pool)))]))

    # rooms --------------------------------------------------------------------------------------
    def room(self, kind: str, x0: float, y0: float, x1: float, y1: float, like: Room | None = None) -> Room:
        rng = self.rng
        r = Room(len(self.rooms), kind, x0, y0, x1, y1)
        if like is not None:
            r.wall_tex, r.floor_tex, r.ceiling_tex, r.texture_set = (
                like.wall_tex,
                like.floor_tex,
                like.ceiling_tex,
                like.texture_set,
            )
        else:
            walls, floors = _ROOM_MATERIALS.get(kind, _ROOM_MATERIALS["default"])
            r.wall_tex = self.material(walls)
            r.floor_tex = self.material(floors)
            r.ceiling_tex = self.tex(TextureSpec("plaster", int(rng.integers(1 << 30))))
            r.texture_set = self.sets
            self.sets += 1
        warm = rng.uniform(-1, 1)
        r.light_rgb = (1.0 + 0.12 * warm, 1.0, 1.0 - 0.12 * warm)
        r.light_power = float(rng.uniform(0.7, 1.3))
        r.ambient = float(rng.uniform(0.25, 0.45))
        lx = r.cx + rng.uniform(-0.25, 0.25) * r.w
        ly = r.cy + rng.uniform(-0.25, 0.25) * r.h
        r.light_xyz = (float(lx), float(ly), self.H - 0.3)
        self.rooms.append(r)
        return r

    def link(self, a: Room, b: Room, kind: str) -> None:
        key = (min(a.room_id, b.room_id), max(a.room_id, b.room_id))
        self.links[key] = kind

    # geometry -----------------------------------------------------------------------------------
    def box(self, lo: tuple[float, float, float], hi: tuple[float, float, float], tex: int | tuple, **kw: Any) -> Box:
        t = (tex,) * 6 if isinstance(tex, int) else tuple(tex)
        b = Box(tuple(map(float, lo)), tuple(map(float, hi)), t, **kw)  # type: ignore[arg-type]
        self.boxes.append(b)
        return b

    def build_structure(self) -> None:
        """Floors, ceilings, walls with openings (doors, wide fronts, open joints) and lintels."""
        rng, H, t = self.rng, self.H, WALL_THICKNESS_M
        for r in self.rooms:
            self.box((r.x0, r.y0, -0.05), (r.x1, r.y1, 0.0), r.floor_tex, uv_m=1.5, kind="floor")
            self.box((r.x0, r.y0, H), (r.x1, r.y1, H + 0.05), r.ceiling_tex, uv_m=2.0, kind="ceiling")
            self.wall_spans[r.room_id] = []
        eps = 1e-6
        # boundaries: (axis, coord, lo, hi, room_below_or_left, room_above_or_right)
        bounds: list[tuple[str, float, float, float, int, int]] = []
        for side in ("x0", "x1", "y0", "y1"):
            for r in self.rooms:
                axis = "x" if side[0] == "x" else "y"  # wall lies on x = c (vertical) or y = c
                c = getattr(r, side)
                lo, hi = (r.y0, r.y1) if axis == "x" else (r.x0, r.x1)
                # pieces of this side shared with other rooms
                pieces: list[tuple[float, float, int]] = []
                for o in self.rooms:
                    if o is r:
                        continue
                    oc = getattr(o, {"x0": "x1", "x1": "x0", "y0": "y1", "y1": "y0"}[side])
                    if abs(oc - c) > eps:
                        continue
                    olo, ohi = (o.y0, o.y1) if axis == "x" else (o.x0, o.x1)
                    a, b = max(lo, olo), min(hi, ohi)
                    if b - a > eps:
                        pieces.append((a, b, o.room_id))
                pieces.sort()
                cur = lo
                rest: list[tuple[float, float, int]] = []
                for a, b, oid in pieces:
                    if a > cur + eps:
                        rest.append((cur, a, -1))
                    rest.append((a, b, oid))
                    cur = max(cur, b)
                if hi > cur + eps:
                    rest.append((cur, hi, -1))
                for a, b, oid in rest:
                    if oid >= 0 and oid < r.room_id:
                        continue  # emitted by the other room
                    first_is_low = side in ("x0", "y0")
                    left, right = (oid, r.room_id) if first_is_low else (r.room_id, oid)
                    bounds.append((axis, c, a, b, left, right))
        for axis, c, a, b, left, right in bounds:
            key = (min(left, right), max(left, right))
            kind = self.links.get(key, "wall") if left >= 0 and right >= 0 else "wall"
            gaps: list[tuple[float, float]] = []
            length = b - a
            if kind == "open":
                gaps = [(a, b)]
            elif kind == "door" and length > 1.1:
                w = min(float(rng.uniform(0.95, 1.1)), length - 0.2)
                m = min(0.35, 0.5 * (length - w))
                s = a + m + float(rng.random()) * max(0.0, (b - m - w) - (a + m))
                gaps = [(s, s + w)]
            elif kind == "wide" and length > 1.5:
                w = min(length - 0.6, float(rng.uniform(0.55, 0.8)) * length, 4.0)
                s = a + 0.5 * (length - w)
                gaps = [(s, s + w)]
            for g0, g1 in gaps:
                self.openings.append(
                    {"kind": kind, "axis": axis, "coord_m": c, "span_m": [g0, g1], "rooms": [left, right]}
                )
            solid = _subtract((a, b), gaps)
            tl = self.rooms[left].wall_tex if left >= 0 else 0
            tr = self.rooms[right].wall_tex if right >= 0 else 0
            if left < 0:
                tl = tr
            if right < 0:
                tr = tl
            for s0, s1 in solid:
                e0 = s0 - (t / 2 if abs(s0 - a) < eps else 0.0)
                e1 = s1 + (t / 2 if abs(s1 - b) < eps else 0.0)
                if axis == "x":
                    self.box((c - t / 2, e0, 0.0), (c + t / 2, e1, H), (tl, tr, tl, tl, tl, tl), kind="wall")
                else:
                    self.box((e0, c - t / 2, 0.0), (e1, c + t / 2, H), (tl, tl, tl, tr, tl, tl), kind="wall")
                for rid, facing in ((left, "-"), (right, "+")):  # the room lies on this side of the wall
                    if rid >= 0:
                        self.wall_spans[rid].append((axis + facing, c, s0, s1))
            if kind == "door":
                for g0, g1 in gaps:
                    if axis == "x":
                        self.box(
                            (c - t / 2, g0, DOOR_HEIGHT_M), (c + t / 2, g1, H), (tl, tr, tl, tl, tl, tl), kind="lintel"
                        )
                    else:
                        self.box(
                            (g0, c - t / 2, DOOR_HEIGHT_M), (g1, c + t / 2, H), (tl, tl, tl, tr, tl, tl), kind="lintel"
                        )

    # decoration ---------------------------------------------------------------------------------
    def free_spans(self, r: Room, margin: float = 0.6) -> list[tuple[str, float, float, float]]:
        """Wall spans of room ``r`` shortened by ``margin`` next to openings (door clearance)."""
        out = []
        for facing, c, s0, s1 in self.wall_spans.get(r.room_id, []):
            lo_lim, hi_lim = (r.y0, r.y1) if facing[0] == "x" else (r.x0, r.x1)
            a = s0 + (margin if s0 > lo_lim + 1e-6 else 0.0)
            b = s1 - (margin if s1 < hi_lim - 1e-6 else 0.0)
            if b - a > 0.3:
                out.append((facing, c, a, b))
        return out

    def against_wall(
        self,
        span: tuple[str, float, float, float],
        u0: float,
        width: float,
        depth: float,
        z0: float,
        z1: float,
        tex: int,
    ) -> Box:
        """A box standing against a wall span: ``u0..u0+width`` along it, ``depth`` into the room."""
        facing, c, _, _ = span
        off = WALL_THICKNESS_M / 2
        if facing == "x+":  # wall at x = c, room on +x side
            return self.box((c + off, u0, z0), (c + off + depth, u0 + width, z1), tex, uv_m=0.8)
        if facing == "x-":
            return self.box((c - off - depth, u0, z0), (c - off, u0 + width, z1), tex, uv_m=0.8)
        if facing == "y+":
            return self.box((u0, c + off, z0), (u0 + width, c + off + depth, z1), tex, uv_m=0.8)
        return self.box((u0, c - off - depth, z0), (u0 + width, c - off, z1), tex, uv_m=0.8)

    def picture(
        self, span: tuple[str, float, float, float], u0: float, width: float, z0: float, z1: float, tex: int, frame: int
    ) -> None:
        """A picture / poster hung on a wall span, its front face showing ``tex`` once."""
        facing = span[0]
        b = self.against_wall(span, u0, width, 0.03, z0, z1, frame)
        front = {"x+": 1, "x-": 0, "y+": 3, "y-": 2}[facing]
        faces = list(b.tex)
        faces[front] = tex
        b.tex = tuple(faces)  # type: ignore[assignment]
        b.kind = "picture"
        b.picture_face = front

    def table(self, x: float, y: float, w: float, d: float, h: float, tex: int) -> None:
        """A table: top slab plus four legs (the slab reaches into the robot's height slice)."""
        self.box((x - w / 2, y - d / 2, h - 0.05), (x + w / 2, y + d / 2, h), tex, uv_m=0.8)
        leg = 0.05
        for sx in (-1, 1):
            for sy in (-1, 1):
                lx, ly = x + sx * (w / 2 - leg), y + sy * (d / 2 - leg)
                self.box((lx - leg / 2, ly - leg / 2, 0.0), (lx + leg / 2, ly + leg / 2, h - 0.05), tex, uv_m=0.8)

    def decorate_pictures(
        self, r: Room, count: int, pool: tuple[str, ...] | None = None, fixed: list[int] | None = None
    ) -> list[int]:
        """Hang ``count`` pictures on the free wall spans of ``r``; returns the photo texture ids used."""
        rng = self.rng
        spans = [s for s in self.free_spans(r, 0.3) if s[3] - s[2] > 1.0]
        used: list[int] = []
        frame = self.tex(TextureSpec("wood", 7))
        for i in range(count):
            if not spans:
                break
            span = spans[int(rng.integers(len(spans)))] if fixed is None else spans[i % len(spans)]
            w = float(rng.uniform(0.6, min(1.4, span[3] - span[2] - 0.2)))
            u0 = float(rng.uniform(span[2] + 0.1, span[3] - 0.1 - w))
            hgt = float(rng.uniform(0.5, 0.9))
            zc = float(rng.uniform(1.55, 1.75))
            tex = fixed[i % len(fixed)] if fixed else self.photo(pool)
            self.picture(span, u0, w, zc - hgt / 2, zc + hgt / 2, tex, frame)
            used.append(tex)
        return used


_ROOM_MATERIALS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "default": (("plaster", "stripes", "damask", "dots"), ("wood", "parquet", "carpet", "tiles")),
    "living": (("damask", "stripes", "brick", "photo_brick"), ("parquet", "wood", "carpet")),
    "kitchen": (("tiles", "plaster", "dots"), ("tiles", "marble")),
    "bath": (("tiles", "marble"), ("tiles",)),
    "bedroom": (("stripes", "dots", "damask", "plaster"), ("carpet", "wood", "parquet")),
    "office": (("plaster", "stripes", "concrete"), ("carpet", "tiles")),
    "corridor": (("brick", "photo_brick", "plaster", "stripes"), ("tiles", "wood", "concrete", "gravel")),
    "connector": (("brick", "concrete", "photo_brick"), ("tiles", "concrete")),
    "hall": (("marble", "concrete", "photo_brick"), ("marble", "tiles", "concrete")),
    "shop": (("brick", "dots", "stripes", "damask"), ("tiles", "wood", "marble")),
    "lobby": (("marble", "damask"), ("marble", "parquet")),
}


def _subtract(span: tuple[float, float], gaps: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out, cur = [], span[0]
    for g0, g1 in sorted(gaps):
        if g0 > cur + 1e-6:
            out.append((cur, g0))
        cur = max(cur, g1)
    if span[1] > cur + 1e-6:
        out.append((cur, span[1]))
    return out


def _split(rng: np.random.Generator, total: float, n: int, lo: float, hi: float) -> list[float]:
    """``n`` widths in [lo, hi]-ish summing to ``total``."""
    w = rng.uniform(lo, hi, size=n)
    w = w * (total / w.sum())
    return [float(x) for x in w]


# ----------------------------------------------------------------------------------------------
# furniture


def _furnish(b: _Builder, r: Room) -> None:
    """Furniture and clutter for a room, against its walls and (big rooms) a table in the middle."""
    rng = b.rng
    spans = [s for s in b.free_spans(r, 0.65) if s[3] - s[2] > 0.6]
    rng.shuffle(spans)  # type: ignore[arg-type]
    wood = b.material(("wood", "parquet"))
    fabric = b.material(("fabric", "carpet"))
    white = b.tex(TextureSpec("marble", 11))
    kind = r.kind
    catalogue: dict[str, list[tuple[float, float, float, int]]] = {
        # width range upper bound, depth, height, texture
        "bedroom": [(2.0, 1.4, 0.5, fabric), (1.2, 0.6, 2.0, wood), (0.5, 0.45, 0.55, wood)],
        "living": [(2.2, 0.9, 0.8, fabric), (1.6, 0.4, 1.8, wood), (1.2, 0.45, 0.6, wood)],
        "kitchen": [(2.4, 0.6, 0.9, white), (0.7, 0.65, 1.8, white), (1.2, 0.6, 0.9, wood)],
        "bath": [(1.6, 0.75, 0.6, white), (0.6, 0.45, 0.85, white), (0.45, 0.6, 0.45, white)],
        "office": [(1.6, 0.75, 0.75, wood), (1.0, 0.45, 1.9, wood), (0.6, 0.6, 1.1, white)],
        "shop": [(2.4, 0.6, 1.0, wood), (1.6, 0.45, 2.0, wood), (1.6, 0.45, 2.0, wood)],
        "dining": [(1.6, 0.45, 0.9, wood), (1.0, 0.5, 1.8, wood)],
        "lobby": [(2.4, 0.7, 1.05, white), (1.4, 0.9, 0.8, fabric)],
    }
    items = catalogue.get(kind, [])
    used: dict[int, float] = {}
    for i, (wmax, depth, height, tex) in enumerate(items):
        if not spans:
            break
        span = spans[i % len(spans)]
        si = i % len(spans)
        start = used.get(si, span[2])
        room_depth = r.w if span[0][0] == "x" else r.h
        if room_depth < depth + 1.3:
            continue
        avail = span[3] - start
        if avail < 0.5:
            continue
        w = float(min(wmax, avail))
        b.against_wall(span, start, w, depth, 0.0, height, tex)
        used[si] = start + w + 0.1
        if kind in ("kitchen", "bath") and height < 1.0:  # clutter on counters (above the slice top)
            for _ in range(int(rng.integers(2, 5))):
                cw = float(rng.uniform(0.1, 0.25))
                u = float(rng.uniform(start, start + max(w - cw, 0.01)))
                clutter = b.tex(
                    TextureSpec(
                        ("tiles", "dots", "stripes", "marble")[int(rng.integers(4))], 100 + int(rng.integers(4))
                    )
                )
                bx = b.against_wall(
                    span,
                    u,
                    cw,
                    float(rng.uniform(0.1, depth - 0.05)),
                    height,
                    height + float(rng.uniform(0.1, 0.4)),
                    clutter,
                )
                bx.uv_m = 0.3
    if kind in ("living", "dining", "kitchen", "office", "lobby") and min(r.w, r.h) > 3.4:
        tw, td = float(rng.uniform(0.8, 1.4)), float(rng.uniform(0.6, 0.9))
        b.table(r.cx + rng.uniform(-0.2, 0.2), r.cy + rng.uniform(-0.2, 0.2), tw, td, 0.75, wood)


# ----------------------------------------------------------------------------------------------
# homes

_HOME_CLASSES = {  # size class -> (rooms per band, two corridors)
    0: (5, True),
    1: (3, False),
    2: (4, False),
    3: (2, True),
    4: (5, False),
}


def _home(b: _Builder, size_class: int, scale: float, units: int | None) -> None:
    rng = b.rng
    per_band, two = _HOME_CLASSES[size_class % 5]
    per_band = units if units is not None else max(1, round(per_band * scale))
    if scale < 0.75:
        two = False
    cw = float(rng.uniform(1.3, 1.6))
    living_w = float(rng.uniform(4.0, 5.2))
    depths = [float(rng.uniform(3.2, 4.0)) for _ in range(3 if two else 2)]
    length = per_band * float(rng.uniform(3.2, 3.9))
    # bands from y = 0 upwards: rooms, corridor, rooms[, corridor, rooms]
    y = 0.0
    bands: list[tuple[str, float, float]] = []
    for i, d in enumerate(depths):
        bands.append(("rooms", y, y + d))
        y += d
        if i < len(depths) - 1:
            bands.append(("corridor", y, y + cw))
            y += cw
    total_h = y
    living = b.room("living", 0.0, 0.0, living_w, total_h)
    kinds = ["kitchen", "bath", "bedroom", "bedroom", "office", "dining", "bedroom", "bath", "bedroom", "office"]
    rng.shuffle(kinds[2:])  # type: ignore[arg-type]
    k_iter = iter(kinds * 3)
    corridors: list[Room] = []
    band_rooms: list[list[Room]] = []
    for kind, y0, y1 in bands:
        if kind == "corridor":
            c = b.room("corridor", living_w, y0, living_w + length, y1)
            b.link(living, c, "open")
            corridors.append(c)
            continue
        widths = _split(rng, length, per_band, 2.6, 4.2)
        x, row = living_w, []
        for w in widths:
            rk = next(k_iter)
            r = b.room(rk, x, y0, x + w, y1)
            row.append(r)
            x += w
        band_rooms.append(row)
    # doors: every room opens onto an adjacent corridor; some neighbours share a door (loops)
    for bi, row in enumerate(band_rooms):
        below = corridors[bi - 1] if bi > 0 else None
        above = corridors[bi] if bi < len(corridors) else None
        for r in row:
            options = [c for c in (below, above) if c is not None]
            if len(options) == 2 and rng.random() < 0.5:
                for c in options:
                    b.link(r, c, "door")
            else:
                b.link(r, options[int(rng.integers(len(options)))], "door")
        for a, c in itertools.pairwise(row):
            if rng.random() < 0.3:
                b.link(a, c, "door")
        if rng.random() < 0.7:
            b.link(living, row[0], "door" if rng.random() < 0.5 else "wide")
    if two and len(corridors) == 2:  # a stair hall joining both corridors at the far end
        mid = band_rooms[1]
        last = mid[-1]
        if last.w > 2.0:
            stair = b.room("connector", last.x1 - 1.6, last.y0, last.x1, last.y1)
            last.x1 -= 1.6
            b.link(stair, corridors[0], "open")
            b.link(stair, corridors[1], "open")
    b.build_structure()
    for r in b.rooms:
        if r.kind not in ("corridor", "connector"):
            _furnish(b, r)
            b.decorate_pictures(r, int(rng.integers(1, 4)))
        else:
            b.decorate_pictures(r, max(1, int(r.w // 3)))


# ----------------------------------------------------------------------------------------------
# commercial spaces

_COMMERCIAL_CLASSES = {  # size class -> (offices per row, shops per row, hall width in office units)
    0: (3, 2, 2),
    1: (3, 2, 1),
    2: (2, 1, 1),
    3: (3, 2, 1),
    4: (3, 2, 1),
}


def _commercial(b: _Builder, size_class: int, scale: float, units: int | None) -> None:
    rng = b.rng
    n_off, n_shop, hall_units = _COMMERCIAL_CLASSES[size_class % 5]
    if units is not None:  # the size knob: offices = knob + 1 (always >= 2 identical offices), shops = knob
        n_off, n_shop = units + 1, max(1, units)
    else:
        n_off = max(2, round(n_off * scale))
        n_shop = max(1, round(n_shop * scale))
    cw = float(rng.uniform(2.0, 2.5))
    office_w = float(rng.uniform(3.0, 3.6))
    length = max(n_off * office_w, n_shop * 3.8)
    d_off, d_mid, d_shop = float(rng.uniform(3.2, 3.6)), float(rng.uniform(4.6, 5.6)), float(rng.uniform(3.4, 4.0))
    x_end = length + 2 * cw
    y_a0, y_a1 = d_off, d_off + cw
    y_b0, y_b1 = y_a1 + d_mid, y_a1 + d_mid + cw
    corr_a = b.room("corridor", 0.0, y_a0, x_end, y_a1)
    corr_b = b.room("corridor", 0.0, y_b0, x_end, y_b1, like=corr_a)
    left = b.room("connector", 0.0, y_a1, cw, y_b0)
    right = b.room("connector", x_end - cw, y_a1, x_end, y_b0, like=left)
    for c in (left, right):
        b.link(c, corr_a, "open")
        b.link(c, corr_b, "open")
    # offices below corridor A: identical materials (aliasing); the ends filled by store rooms
    template: Room | None = None
    x = cw  # the footprint corners beyond the corridor ends stay outside the building
    offices: list[Room] = []
    for w in [length / n_off] * n_off:
        r = b.room("office", x, 0.0, x + w, d_off, like=template)
        template = template or r
        b.link(r, corr_a, "door")
        offices.append(r)
        x += w
    for a, c in itertools.pairwise(offices):
        if rng.random() < 0.25:
            b.link(a, c, "door")
    # middle block: a hall with pillars and a lobby or more offices
    hall_w = min(length, hall_units * 4.5 + float(rng.uniform(0, 1.5)))
    hx0 = cw + float(rng.uniform(0, length - hall_w))
    hx1 = hx0 + hall_w
    if hx0 - cw < 2.5:  # too thin for a room of its own: the hall takes it
        hx0 = cw
    if x_end - cw - hx1 < 2.5:
        hx1 = x_end - cw
    hall = b.room("hall", hx0, y_a1, hx1, y_b0)
    b.link(hall, corr_a, "wide")
    b.link(hall, corr_b, "wide")
    rest = [(cw, hx0), (hx1, x_end - cw)]
    for x0, x1 in rest:
        if x1 - x0 < 2.5:
            continue
        r = b.room("lobby", x0, y_a1, x1, y_b0)
        b.link(r, corr_a if rng.random() < 0.5 else corr_b, "door")
    # shops above corridor B with wide fronts and a sign
    shop_sets: list[Room] = []
    widths = _split(rng, length, n_shop, 3.2, 4.4)
    x = cw
    shops: list[Room] = []
    for i, w in enumerate(widths):
        like = shop_sets[i % 2] if len(shop_sets) == 2 else None
        r = b.room("shop", x, y_b1, x + w, y_b1 + d_shop, like=like)
        if like is None:
            shop_sets.append(r)
        b.link(r, corr_b, "wide")
        shops.append(r)
        x += w
    b.build_structure()
    poster_pool = [b.photo() for _ in range(3)]
    for r in b.rooms:
        if r.kind == "office":
            _furnish(b, r)
            b.decorate_pictures(r, 2, fixed=poster_pool[:2])  # the same posters in every office
        elif r.kind == "shop":
            _furnish(b, r)
            b.decorate_pictures(r, 1)
        elif r.kind == "lobby":
            _furnish(b, r)
            b.decorate_pictures(r, 2)
        elif r.kind in ("corridor", "connector"):
            b.decorate_pictures(r, max(1, int(r.w // 5) + int(r.h // 5)))
        elif r.kind == "hall":
            b.decorate_pictures(r, 3)
    # shop signs above the wide fronts (outside, facing corridor B)
    for op in b.openings:
        rooms = [b.rooms[i] for i in op["rooms"] if i >= 0]
        if op["kind"] == "wide" and any(r.kind == "shop" for r in rooms) and op["axis"] == "y":
            g0, g1 = op["span_m"]
            c = op["coord_m"]
            sign = b.photo()
            frame = b.tex(TextureSpec("concrete", 5))
            bx = b.box(
                (g0 + 0.2, c - WALL_THICKNESS_M / 2 - 0.04, 2.2), (g1 - 0.2, c - WALL_THICKNESS_M / 2, 2.75), frame
            )
            faces = list(bx.tex)
            faces[2] = sign
            bx.tex = tuple(faces)  # type: ignore[assignment]
            bx.kind, bx.picture_face = "picture", 2
    # pillars in the hall
    pillar_tex = b.material(("marble", "concrete", "photo_brick"))
    step = float(rng.uniform(2.8, 3.2))
    xs = np.arange(hall.x0 + 1.4, hall.x1 - 1.3, step)
    ys = np.arange(hall.y0 + 1.4, hall.y1 - 1.3, step)
    for px in xs:
        for py in ys:
            b.box((px - 0.2, py - 0.2, 0.0), (px + 0.2, py + 0.2, b.H), pillar_tex, uv_m=1.0, kind="pillar")


# ----------------------------------------------------------------------------------------------
# corridor clutter (sim.clutter > 0; off in the sim-2 benchmark worlds)


def _clutter(b: _Builder, density: float, rng: np.random.Generator) -> None:
    """Things that stand along corridor and hall walls in real buildings: door casings on the
    corridor side of every door, and cabinets, radiators, plants, blade signs (perpendicular to the
    wall, above the robot's height slice) and pilasters.

    Slots are drawn every 1.2-2.4 m along each free wall span (the first 0.1-0.5 m from its start),
    and each slot holds an item that fits with probability ``density``. Deep items never leave
    less than 1.0 m of free corridor width. The aim: shorter sight lines and more near-field
    parallax, so that two views a node apart differ more than two GT-adjacent views (measured: no
    gain in RAVEL's F1, docs/mapping.md). ``rng`` is separate from the layout's, so a world with
    clutter has exactly the rooms, materials and furniture of the same world without it.
    """
    saved, b.rng = b.rng, rng  # material() and photo() draw from b.rng
    try:
        metal = b.tex(TextureSpec("stripes", 301))
        casing = b.material(("wood", "marble", "concrete"))
        open_kinds = ("corridor", "connector", "hall")
        for op in b.openings:  # door casings on the corridor side of every door
            if op["kind"] != "door":
                continue
            c, (g0, g1) = op["coord_m"], op["span_m"]
            for rid, sign in zip(op["rooms"], (-1.0, 1.0)):
                if rid < 0 or b.rooms[rid].kind not in open_kinds:
                    continue
                face = c + sign * WALL_THICKNESS_M / 2
                d0, d1 = sorted((face, face + sign * 0.05))
                for u0, u1, z0, z1 in (
                    (g0 - 0.08, g0, 0.0, DOOR_HEIGHT_M + 0.08),
                    (g1, g1 + 0.08, 0.0, DOOR_HEIGHT_M + 0.08),
                    (g0 - 0.08, g1 + 0.08, DOOR_HEIGHT_M, DOOR_HEIGHT_M + 0.08),
                ):
                    if op["axis"] == "x":
                        b.box((d0, u0, z0), (d1, u1, z1), casing, uv_m=0.8)
                    else:
                        b.box((u0, d0, z0), (u1, d1, z1), casing, uv_m=0.8)
        for r in b.rooms:
            if r.kind not in open_kinds:
                continue
            for span in b.free_spans(r, 0.35):
                facing = span[0]
                across = r.w if facing[0] == "x" else r.h  # room size perpendicular to this wall
                max_depth = min(0.45, (across - 1.0) / 2.0 - WALL_THICKNESS_M / 2)
                u = span[2] + float(rng.uniform(0.1, 0.5))
                while u < span[3] - 0.3:
                    room_left = span[3] - u
                    fits = [
                        k
                        for k, ok in (
                            ("cabinet", max_depth >= 0.3 and room_left > 0.7),
                            ("radiator", room_left > 0.5),
                            ("plant", max_depth >= 0.35 and room_left > 0.5),
                            ("blade_sign", True),
                            ("pilaster", True),
                        )
                        if ok
                    ]
                    kind = fits[int(rng.integers(len(fits)))]
                    if rng.random() < density:
                        if kind == "cabinet":
                            w = float(rng.uniform(0.6, min(1.2, room_left)))
                            tex = b.material(("wood", "marble", "concrete"))
                            b.against_wall(span, u, w, min(0.4, max_depth), 0.0, float(rng.uniform(0.9, 1.9)), tex)
                            u += w
                        elif kind == "radiator":
                            w = float(rng.uniform(0.5, min(1.2, room_left)))
                            b.against_wall(span, u, w, 0.1, 0.15, float(rng.uniform(0.6, 0.8)), metal).uv_m = 0.3
                            u += w
                        elif kind == "plant":
                            w = float(rng.uniform(0.35, 0.5))
                            tex = b.material(("fabric", "gravel", "grass"))
                            b.against_wall(span, u, w, min(w, max_depth), 0.0, float(rng.uniform(0.9, 1.6)), tex)
                            u += w
                        elif kind == "blade_sign":
                            face = b.photo()
                            frame = b.tex(TextureSpec("concrete", 5))
                            z0 = float(rng.uniform(1.9, 2.1))
                            sign = b.against_wall(span, u, 0.04, float(rng.uniform(0.35, 0.5)), z0, z0 + 0.3, frame)
                            faces = list(sign.tex)
                            side = {"x+": 2, "x-": 2, "y+": 0, "y-": 0}[facing]  # the faces seen along the corridor
                            faces[side] = faces[side + 1] = face
                            sign.tex = tuple(faces)  # type: ignore[assignment]
                            u += 0.04
                        else:  # pilaster
                            w = float(rng.uniform(0.2, 0.3))
                            b.against_wall(span, u, w, float(rng.uniform(0.08, 0.12)), 0.0, b.H, r.wall_tex)
                            u += w
                    u += float(rng.uniform(1.2, 2.4))
    finally:
        b.rng = saved


def default_units(family: str, size_class: int, scale: float = 1.0) -> int:
    """The size knob of a family and size class: rooms per band (homes) or offices per row (commercial)."""
    if family == "home":
        return max(1, round(_HOME_CLASSES[size_class % 5][0] * scale))
    return max(1, round((_COMMERCIAL_CLASSES[size_class % 5][0] - 1) * scale))


def generate(scene: str, seed: int = -1, scale: float = 1.0, units: int | None = None, clutter: float = 0.0) -> World:
    """Generate world ``scene`` (``home-K`` / ``commercial-K``) from ``seed`` (-1 = the scene default).

    ``units`` overrides the size knob (rooms per band / offices per row, see :func:`default_units`);
    the dataset writer uses it to land the benchmark worlds in the paper's image-count range.
    ``clutter`` in [0, 1] adds corridor and hall clutter (:func:`_clutter`; 0 = none, the sim-2 worlds).

    Returns:
        The :class:`World` (rooms, boxes, texture specs); deterministic in (scene, seed, scale).
    """
    family, k = parse_scene(scene)
    if seed < 0:
        seed = default_seed(family, k)
    if not (0.05 <= scale <= 4.0) or not math.isfinite(scale):
        raise UserError("--scale", f"scale must be in [0.05, 4], got {scale}")
    if not (0.0 <= clutter <= 1.0) or not math.isfinite(clutter):
        raise UserError("sim.clutter", f"clutter must be in [0, 1], got {clutter}")
    fam = 0 if family == "home" else 1
    rng = np.random.default_rng([seed, k, fam])
    height = float(rng.uniform(2.5, 2.7)) if family == "home" else float(rng.uniform(2.9, 3.2))
    b = _Builder(rng, height)
    if family == "home":
        _home(b, k, scale, units)
    else:
        _commercial(b, k, scale, units)
    if clutter > 0.0:
        _clutter(b, clutter, np.random.default_rng([seed, k, fam, 11]))
    return World(
        name=scene,
        family=family,
        size_class=k % 5,
        seed=seed,
        scale=scale,
        wall_height_m=height,
        rooms=b.rooms,
        boxes=b.boxes,
        textures=b.textures,
        openings=b.openings,
    )


def nearest_rect(rects: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Index of the axis-aligned rectangle (``[R x 4]`` x0, y0, x1, y1) nearest to each point of
    ``xy [N x 2]`` (0 inside; ties to the first rectangle): ``[N]`` int."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    out = np.zeros(len(xy), np.int64)
    best = np.full(len(xy), np.inf)
    for i, (x0, y0, x1, y1) in enumerate(np.asarray(rects, np.float64)):
        dx = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - xy[:, 1], xy[:, 1] - y1), 0.0)
        d = dx * dx + dy * dy
        closer = d < best - 1e-12
        out[closer] = i
        best[closer] = d[closer]
    return out


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles (rad) wrapped to (-pi, pi]; of a difference, the signed smallest turn."""
    return np.arctan2(np.sin(a), np.cos(a))
