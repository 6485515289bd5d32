"""Terrains of the paper's experiments, as a height profile h(x) along the course.

A terrain is first an analytic profile (piecewise-constant segments), then a height map sampled at
``map_resolution`` (≤ d_m), and in PyBullet the height map's runs of equal height merged into
static boxes: true vertical risers, and about twice as fast as a heightfield.
"""

from dataclasses import dataclass

import numpy as np

from pipeline.errors import ConfigError
from pipeline.sim.bullet import p
from pipeline.sim.specs import TerrainSpec


@dataclass(frozen=True)
class Terrain:
    name: str
    edges: np.ndarray     # segment boundaries along x (m), increasing; len = len(heights) + 1
    heights: np.ndarray   # segment heights (m)
    start_x: float
    goal_x: float
    width: float
    resolution: float
    params: dict[str, float]

    @property
    def feature_span(self) -> tuple[float, float]:
        """(first, last) x where the ground's height changes: the course's feature, from its first edge to
        its last (the approach before it, the level-off after)."""
        changes = self.edges[1: len(self.heights)][self.heights[1:] != self.heights[:-1]]  # segment i starts at edge i
        return (float(changes.min()), float(changes.max())) if len(changes) else (self.goal_x, self.goal_x)

    def height(self, x: np.ndarray | float) -> np.ndarray:
        """Analytic ground height h(x); outside the course, the nearest end segment."""
        i = np.clip(np.searchsorted(self.edges, x, side="right") - 1, 0, len(self.heights) - 1)
        return self.heights[i]

    def height_map(self) -> tuple[np.ndarray, np.ndarray]:
        """(cell centres x, cell heights) at ``resolution``: what the simulator builds."""
        n = int(np.ceil((self.edges[-1] - self.edges[0]) / self.resolution))
        xc = self.edges[0] + (np.arange(n) + 0.5) * self.resolution
        return xc, self.height(xc)

    def boxes(self) -> list[tuple[float, float, float]]:
        """Merged runs of equal height as (x_start, x_end, height), heights > 0 only."""
        xc, hc = self.height_map()
        runs, start = [], 0
        for i in range(1, len(hc) + 1):
            if i == len(hc) or hc[i] != hc[start]:
                if hc[start] > 0:
                    runs.append((float(xc[start] - self.resolution / 2), float(xc[i - 1] + self.resolution / 2),
                                 float(hc[start])))
                start = i
        return runs


GEOMETRY = ("height", "length", "riser", "tread", "steps")  # the parameters ``randomize`` may draw


def _positive(spec: TerrainSpec, *keys: str) -> None:
    for k in keys:
        value = getattr(spec, k)
        if value is None or float(value) <= 0:
            raise ConfigError(f"terrain.{k}={value} must be > 0 (terrain '{spec.name}')")


def sample_parameters(spec: TerrainSpec, rng: np.random.Generator) -> dict[str, float]:
    """The terrain's geometric parameters, drawn from ``terrain.randomize`` ranges when given."""
    params = {k: float(getattr(spec, k)) for k in GEOMETRY if getattr(spec, k) is not None}
    for key, (lo, hi) in spec.randomize.items():
        if key not in params:
            raise ConfigError(f"terrain.randomize.{key}: terrain '{spec.name}' has no parameter '{key}'")
        params[key] = float(rng.uniform(lo, hi)) if key != "steps" else float(rng.integers(int(lo), int(hi) + 1))
    return params


def build_terrain(spec: TerrainSpec, d_m: float, rng: np.random.Generator | None = None) -> Terrain:
    """The profile of ``spec``, its geometry drawn with ``rng``; every error names the offending key."""
    kind = spec.kind
    res = spec.map_resolution
    if res <= 0 or res > d_m + 1e-12:
        raise ConfigError(f"terrain.map_resolution={res} must be in (0, d_m={d_m}]: a coarser map cannot "
                          "resolve the height sequence")
    params = sample_parameters(spec, rng or np.random.default_rng(0))
    x0 = spec.feature_x
    edges: list[float] = [spec.start_x - 1.5, x0]
    heights: list[float] = [0.0]
    if kind == "flat":
        end = x0
    elif kind in ("block", "multi_height"):
        blocks = [params["height"]] if kind == "block" else list(spec.heights or ())
        if kind == "block":
            _positive(spec, "height", "length")
        if any(h <= 0 for h in blocks):
            raise ConfigError(f"terrain.heights={blocks}: block heights must be > 0")
        length = params.get("length", spec.length if spec.length is not None else 0.6)
        x = x0
        for i, h in enumerate(blocks):
            heights += [h, 0.0]
            x += length
            edges.append(x)
            if i < len(blocks) - 1:
                x += spec.gap
                edges.append(x)
        end = x
    else:
        _positive(spec, "riser", "tread", "steps")
        n, riser, tread = int(params["steps"]), params["riser"], params["tread"]
        levels = [riser * (i + 1) for i in range(n)]
        if kind == "stairs_down":  # start on the top platform, descend to 0
            heights = [n * riser]
            levels = [riser * (n - 1 - i) for i in range(n)]
        x = x0
        for i, h in enumerate(levels):
            heights.append(h)
            x += tread if i < n - 1 else spec.landing
            edges.append(x)
        end = edges[-1] - spec.landing  # the last edge (top for ascent, bottom for descent)
    goal_x = spec.goal_x if spec.goal_x is not None else end + spec.goal_margin
    if goal_x <= spec.start_x:
        raise ConfigError(f"terrain.goal_x={goal_x} lies behind the start x={spec.start_x}")
    course_end = max(edges[-1], goal_x + 1.5)
    if edges[-1] < course_end:
        edges.append(course_end)
        heights.append(heights[-1] if kind == "stairs_up" else 0.0)
    return Terrain(spec.name, np.array(edges), np.array(heights), spec.start_x, goal_x, spec.width, res, params)


def load_into(client: int, terrain: Terrain, group: int, mask: int, friction: float) -> list[int]:
    """Static ground plane and boxes; returns the body ids."""
    ids = []
    plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
    ids.append(p.createMultiBody(0, plane, physicsClientId=client))
    for x0, x1, h in terrain.boxes():
        half = [(x1 - x0) / 2, terrain.width / 2, h / 2]
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
        ids.append(p.createMultiBody(0, shape, visual, [(x0 + x1) / 2, 0, h / 2], physicsClientId=client))
    for body in ids:
        p.changeDynamics(body, -1, lateralFriction=friction, restitution=0.0, physicsClientId=client)
        p.setCollisionFilterGroupMask(body, -1, group, mask, physicsClientId=client)
    return ids
