"""Procedural indoor scenes built from primitives, in two families, with scene-disjoint splits.

A scene is a pure function of ``(family, scene_seed)``: a floor plan of obstacles
(:class:`~cstwm_envs.geometry.Box` / :class:`~cstwm_envs.geometry.Cylinder`, each with a
colour) plus floor, wall and light settings. The same description drives the renderer
(SAPIEN visual actors), the exact 2D collision check, the humans' path planner and the
top-down map, so they can never disagree.

Families (they look and lay out differently, for the paper's cross-dataset transfer):

- ``apartment``: a 2x2 or 2x3 grid of rooms (3.5-5 m) with interior walls pierced by
  doorways (1.2-1.7 m), warm wall and wooden floor colours, furniture along the walls:
  tables and sofas (low: they block motion but not the view), wardrobes and bookshelves
  (tall: they occlude), potted plants.
- ``hall``: one open hall (12-16 m x 10-13 m), cool concrete colours, a jittered grid of
  round pillars, rows of tall shelves, and scattered crates.

Splits (fixed; see :data:`SPLITS`): per family, train scenes are seeds 0-199, val
scenes 1000-1019, test scenes 2000-2019. An episode seed ``s`` uses the scene
``SPLITS[split][s % len(range)]``, so seeds 0..19 of val visit each val scene once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cstwm_envs.geometry import Box, Cylinder, ObstacleMap

FAMILIES = ("apartment", "hall")
SPLITS: dict[str, range] = {
    "train": range(0, 200),
    "val": range(1000, 1020),
    "test": range(2000, 2020),
}
WALL_HEIGHT = 2.6
EYE_LINE = 1.0  # obstacles lower than this do not block the camera's view of a person


def scene_seed_for(split: str, episode_seed: int) -> int:
    """The scene an episode seed uses in a split (``SPLITS[split][seed % n]``)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    seeds = SPLITS[split]
    return seeds[int(episode_seed) % len(seeds)]


def split_of_scene(scene_seed: int) -> str:
    """Inverse of :func:`scene_seed_for`: which split a scene seed belongs to."""
    for name, seeds in SPLITS.items():
        if scene_seed in seeds:
            return name
    raise ValueError(f"scene seed {scene_seed} is in no split ({ {k: (v.start, v.stop) for k, v in SPLITS.items()} })")


@dataclass(frozen=True)
class Prop:
    """One obstacle with its look."""

    shape: Box | Cylinder
    rgb: tuple[float, float, float]
    kind: str  # wall, table, sofa, shelf, wardrobe, plant, pillar, crate


@dataclass
class Scene:
    family: str
    seed: int
    bounds: tuple[float, float, float, float]
    props: list[Prop]
    floor_rgb: tuple[float, float, float]
    ceiling_rgb: tuple[float, float, float]
    light: float  # directional light intensity scale
    obstacle_map: ObstacleMap = field(init=False)

    def __post_init__(self):
        self.obstacle_map = ObstacleMap(
            boxes=[p.shape for p in self.props if isinstance(p.shape, Box)],
            cylinders=[p.shape for p in self.props if isinstance(p.shape, Cylinder)],
            bounds=self.bounds,
        )

    @property
    def size(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.bounds
        return x1 - x0, y1 - y0


def make_scene(family: str, scene_seed: int) -> Scene:
    """Build the scene ``scene_seed`` of ``family`` (deterministic)."""
    if family not in FAMILIES:
        raise ValueError(f"scene family must be one of {FAMILIES}, got {family!r}")
    rng = np.random.default_rng([int(scene_seed), FAMILIES.index(family), 7])
    return _apartment(rng, scene_seed) if family == "apartment" else _hall(rng, scene_seed)


def _jitter(rng, rgb, amount=0.06):
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0.0, 1.0)) for c in rgb)


def _outer_walls(bounds, rgb, thickness=0.15):
    x0, y0, x1, y1 = bounds
    w, h, t = x1 - x0, y1 - y0, thickness
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return [
        Prop(Box((cx, y0 - t), (w / 2 + 2 * t, t), 0.0, WALL_HEIGHT), rgb, "wall"),
        Prop(Box((cx, y1 + t), (w / 2 + 2 * t, t), 0.0, WALL_HEIGHT), rgb, "wall"),
        Prop(Box((x0 - t, cy), (t, h / 2 + 2 * t), 0.0, WALL_HEIGHT), rgb, "wall"),
        Prop(Box((x1 + t, cy), (t, h / 2 + 2 * t), 0.0, WALL_HEIGHT), rgb, "wall"),
    ]


def _wall_with_doors(axis: str, at: float, lo: float, hi: float, doors, rgb, t=0.08):
    """Wall segments along ``axis`` ('x' or 'y') at coordinate ``at`` from lo to hi, minus door gaps."""
    props, start = [], lo
    for centre, width in sorted(doors) + [(hi + 1e9, 0.0)]:
        end = min(centre - width / 2, hi)
        if end - start > 0.05:
            mid, half = (start + end) / 2, (end - start) / 2
            shape = Box((mid, at), (half, t), 0.0, WALL_HEIGHT) if axis == "x" else Box((at, mid), (t, half), 0.0, WALL_HEIGHT)
            props.append(Prop(shape, rgb, "wall"))
        start = centre + width / 2
    return props


FURNITURE = {  # kind: (half length range, half depth range, height range, tall?)
    "table": ((0.4, 0.7), (0.3, 0.45), (0.72, 0.78)),
    "sofa": ((0.7, 1.0), (0.35, 0.45), (0.8, 0.9)),
    "shelf": ((0.4, 0.9), (0.18, 0.25), (1.7, 2.1)),
    "wardrobe": ((0.45, 0.7), (0.28, 0.35), (1.9, 2.2)),
}


def _apartment(rng, seed) -> Scene:
    cols, rows = (2, 2) if rng.random() < 0.5 else (3, 2)
    widths = rng.uniform(3.5, 5.0, size=cols)
    depths = rng.uniform(3.5, 5.0, size=rows)
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    ys = np.concatenate([[0.0], np.cumsum(depths)])
    bounds = (0.0, 0.0, float(xs[-1]), float(ys[-1]))
    wall_rgb = _jitter(rng, [(0.86, 0.8, 0.7), (0.78, 0.84, 0.8), (0.9, 0.86, 0.8)][rng.integers(3)])
    props = _outer_walls(bounds, wall_rgb)
    # Interior walls between rooms, each with one doorway per room it separates.
    for x in xs[1:-1]:
        doors = [(rng.uniform(y0 + 0.9, y1 - 0.9), rng.uniform(1.2, 1.7)) for y0, y1 in zip(ys[:-1], ys[1:])]
        props += _wall_with_doors("y", float(x), 0.0, bounds[3], doors, wall_rgb)
    for y in ys[1:-1]:
        doors = [(rng.uniform(x0 + 0.9, x1 - 0.9), rng.uniform(1.2, 1.7)) for x0, x1 in zip(xs[:-1], xs[1:])]
        props += _wall_with_doors("x", float(y), 0.0, bounds[2], doors, wall_rgb)
    door_points = _door_centres(props, bounds)
    wood = _jitter(rng, (0.55, 0.38, 0.22), 0.08)
    palette = {"table": wood, "sofa": _jitter(rng, (0.3, 0.35, 0.55), 0.1),
               "shelf": _jitter(rng, (0.45, 0.3, 0.2), 0.06), "wardrobe": _jitter(rng, (0.75, 0.72, 0.66), 0.05)}
    for x0, x1 in zip(xs[:-1], xs[1:]):
        for y0, y1 in zip(ys[:-1], ys[1:]):
            room = (x0, y0, x1, y1)
            for _ in range(rng.integers(2, 5)):
                kind = ("table", "sofa", "shelf", "wardrobe")[rng.integers(4)]
                prop = _place_against_wall(rng, kind, room, palette[kind], door_points)
                if prop is not None and not _overlaps(prop, props):
                    props.append(prop)
            if rng.random() < 0.6:
                cx, cy = rng.uniform(x0 + 0.4, x1 - 0.4), rng.uniform(y0 + 0.4, y1 - 0.4)
                plant = Prop(Cylinder((float(cx), float(cy)), float(rng.uniform(0.18, 0.3)), float(rng.uniform(0.9, 1.5))),
                             _jitter(rng, (0.2, 0.5, 0.25), 0.08), "plant")
                if not _overlaps(plant, props, margin=0.9) and min(np.hypot(cx - d[0], cy - d[1]) for d in door_points) > 1.2:
                    props.append(plant)
    return Scene("apartment", int(seed), bounds, props, floor_rgb=_jitter(rng, (0.62, 0.48, 0.34), 0.08),
                 ceiling_rgb=(0.95, 0.95, 0.93), light=float(rng.uniform(0.8, 1.2)))


def _door_centres(props, bounds):
    """Rough door locations: gaps are where walls end; used only to keep furniture out of doorways."""
    ends = []
    for p in props:
        if p.kind != "wall":
            continue
        (cx, cy), (hx, hy) = p.shape.center, p.shape.half_size
        ends += [(cx - hx, cy), (cx + hx, cy)] if hx > hy else [(cx, cy - hy), (cx, cy + hy)]
    return ends


def _place_against_wall(rng, kind, room, rgb, door_points):
    (hl0, hl1), (hd0, hd1), (h0, h1) = FURNITURE[kind]
    hl, hd, height = rng.uniform(hl0, hl1), rng.uniform(hd0, hd1), rng.uniform(h0, h1)
    x0, y0, x1, y1 = room
    side = rng.integers(4)
    gap = 0.1
    if side in (0, 1):  # against a wall along x (bottom/top)
        if x1 - x0 < 2 * hl + 0.6:
            return None
        cx = rng.uniform(x0 + hl + 0.3, x1 - hl - 0.3)
        cy = y0 + hd + gap if side == 0 else y1 - hd - gap
        shape = Box((float(cx), float(cy)), (float(hl), float(hd)), 0.0, float(height))
    else:
        if y1 - y0 < 2 * hl + 0.6:
            return None
        cy = rng.uniform(y0 + hl + 0.3, y1 - hl - 0.3)
        cx = x0 + hd + gap if side == 2 else x1 - hd - gap
        shape = Box((float(cx), float(cy)), (float(hl), float(hd)), math.pi / 2, float(height))
    if kind == "table":  # tables stand in the room, not against the wall
        shape = Box((float(np.clip(shape.center[0], x0 + 1.2, x1 - 1.2)), float(np.clip(shape.center[1], y0 + 1.2, y1 - 1.2))),
                    shape.half_size, float(rng.uniform(0, math.pi)), shape.height)
    if min(np.hypot(shape.center[0] - d[0], shape.center[1] - d[1]) for d in door_points) < hl + 1.0:
        return None
    return Prop(shape, rgb, kind)


def _overlaps(prop: Prop, props: list[Prop], margin: float = 0.7) -> bool:
    """True when ``prop`` comes within ``margin`` of any non-wall prop (keeps walkable gaps)."""
    others = [p.shape for p in props if p.kind != "wall"]
    if not others:
        return False
    probe = ObstacleMap(boxes=[s for s in others if isinstance(s, Box)],
                        cylinders=[s for s in others if isinstance(s, Cylinder)],
                        bounds=(-1e3, -1e3, 1e3, 1e3))
    return bool(np.min(probe.signed_distance(_outline(prop.shape))) < margin)


def _outline(shape) -> np.ndarray:
    """Points [K, 2] on the footprint's boundary and centre (for clearance checks between props)."""
    if isinstance(shape, Cylinder):
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        pts = np.stack([np.cos(ang), np.sin(ang)], -1) * shape.radius
    else:
        hx, hy = shape.half_size
        u = np.linspace(-1, 1, 9)
        pts = np.concatenate([np.stack([u * hx, np.full_like(u, s * hy)], -1) for s in (-1, 1)]
                             + [np.stack([np.full_like(u, s * hx), u * hy], -1) for s in (-1, 1)])
        c, s = math.cos(shape.yaw), math.sin(shape.yaw)
        pts = pts @ np.array([[c, s], [-s, c]])
    return np.concatenate([pts, np.zeros((1, 2))]) + np.asarray(shape.center)


def _hall(rng, seed) -> Scene:
    w, h = rng.uniform(12.0, 16.0), rng.uniform(10.0, 13.0)
    bounds = (0.0, 0.0, float(w), float(h))
    wall_rgb = _jitter(rng, (0.62, 0.66, 0.7), 0.05)
    props = _outer_walls(bounds, wall_rgb)
    pillar_rgb = _jitter(rng, (0.72, 0.72, 0.74), 0.04)
    spacing = rng.uniform(3.8, 4.8)
    for px in np.arange(spacing, w - 1.0, spacing):
        for py in np.arange(spacing, h - 1.0, spacing):
            if rng.random() < 0.8:
                c = (float(px + rng.uniform(-0.3, 0.3)), float(py + rng.uniform(-0.3, 0.3)))
                props.append(Prop(Cylinder(c, float(rng.uniform(0.25, 0.4)), WALL_HEIGHT + 1.4), pillar_rgb, "pillar"))
    shelf_rgb = _jitter(rng, (0.2, 0.35, 0.6), 0.08)
    for _ in range(rng.integers(3, 6)):
        hl = rng.uniform(1.0, 2.2)
        yaw = 0.0 if rng.random() < 0.5 else math.pi / 2
        c = (float(rng.uniform(1.5, w - 1.5)), float(rng.uniform(1.5, h - 1.5)))
        prop = Prop(Box(c, (float(hl), 0.3), yaw, float(rng.uniform(1.8, 2.3))), shelf_rgb, "shelf")
        if not _overlaps(prop, props, margin=1.0):
            props.append(prop)
    crate_rgb = _jitter(rng, (0.7, 0.55, 0.3), 0.08)
    for _ in range(rng.integers(3, 7)):
        s = rng.uniform(0.3, 0.55)
        c = (float(rng.uniform(1.0, w - 1.0)), float(rng.uniform(1.0, h - 1.0)))
        prop = Prop(Box(c, (float(s), float(s)), float(rng.uniform(0, math.pi)), float(rng.uniform(0.5, 1.3))), crate_rgb, "crate")
        if not _overlaps(prop, props, margin=1.0):
            props.append(prop)
    return Scene("hall", int(seed), bounds, props, floor_rgb=_jitter(rng, (0.5, 0.5, 0.48), 0.06),
                 ceiling_rgb=(0.8, 0.82, 0.85), light=float(rng.uniform(0.9, 1.3)))
