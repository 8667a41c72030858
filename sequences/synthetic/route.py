"""Drives through the synthetic town: a walk on the street grid, smooth turns, a speed law.

A route is a walk over the grid's intersections (no U-turns), driven in the right-hand lane:
straight lane segments joined by circular arcs at turns (tighter for right turns), plus a slow
lateral wander of a few decimetres. The speed follows cruise speeds per street, limited by a
lateral acceleration in curves and by bounded acceleration and braking. The route is sampled
densely (every `DS_M` along the path), and poses at any time are interpolated from the samples.
The camera is level: heading only, no pitch or roll.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fabslam.core.geometry import make_pose

DS_M = 0.05
R_RIGHT_M = 6.0
R_LEFT_M = 9.0
A_LAT = 2.5
A_ACC = 1.2
A_DEC = 2.0
# turn preference at an intersection (straight, right, left): right turns close loops fastest
TURN_WEIGHTS = (0.3, 0.45, 0.25)

Node = tuple[int, int]


@dataclass(frozen=True)
class Route:
    """A drive, sampled densely along the path.

    Attributes:
        xy: (N, 2) cam0 positions in the town ground plane (m).
        heading: (N,) unwrapped heading of the camera's optical axis (rad, from +x).
        t: (N,) time at each sample (s), strictly increasing, from 0.
        nodes: intersections (i, j) visited, in order (the first is behind the start point).
        node_t: (len(nodes),) time at which each node is passed (s); the first is negative.
    """

    xy: np.ndarray
    heading: np.ndarray
    t: np.ndarray
    nodes: tuple[Node, ...]
    node_t: np.ndarray

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def state(self, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (M, 2) and headings (M,) at times (M,) s (clamped to the route)."""
        tq = np.clip(np.asarray(t_query, dtype=np.float64), 0.0, self.t[-1])
        x = np.interp(tq, self.t, self.xy[:, 0])
        y = np.interp(tq, self.t, self.xy[:, 1])
        return np.stack([x, y], axis=1), np.interp(tq, self.t, self.heading)

    def poses(self, t_query: np.ndarray, cam_h: float) -> np.ndarray:
        """(M, 4, 4) level poses T_town_cam0 at times (M,) s; cam0 at height cam_h (m)."""
        xy, psi = self.state(t_query)
        return level_poses(xy, psi, cam_h)

    def directed_edges(self, t_end: float) -> list[tuple[Node, Node]]:
        """Street segments (node a -> node b) driven completely within [0, t_end]."""
        out = []
        for k in range(len(self.nodes) - 1):
            if self.node_t[k] >= 0.0 and self.node_t[k + 1] <= t_end:
                out.append((self.nodes[k], self.nodes[k + 1]))
        return out


def level_poses(xy: np.ndarray, heading: np.ndarray, cam_h: float) -> np.ndarray:
    """Level camera poses T_town_cam: x right, y down (town -z), z forward along `heading`.

    Args:
        xy: (M, 2) positions (m); heading: (M,) rad from +x; cam_h: height (m).

    Returns:
        (M, 4, 4) float64 poses.
    """
    c, s = np.cos(heading), np.sin(heading)
    zeros = np.zeros_like(c)
    fwd = np.stack([c, s, zeros], axis=1)
    right = np.stack([s, -c, zeros], axis=1)
    down = np.broadcast_to([0.0, 0.0, -1.0], fwd.shape)
    R = np.stack([right, down, fwd], axis=2)
    t = np.concatenate([xy, np.full((len(xy), 1), cam_h)], axis=1)
    return make_pose(R, t)


def _right(d: np.ndarray) -> np.ndarray:
    return np.array([d[1], -d[0]])


def walk(rng: np.random.Generator, n_lines: int, n_steps: int) -> list[Node]:
    """A random walk over the (n_lines x n_lines) intersection grid without U-turns."""
    while True:
        a = (int(rng.integers(0, n_lines)), int(rng.integers(0, n_lines)))
        nbrs = _neighbours(a, n_lines)
        if nbrs:
            break
    nodes = [a, nbrs[int(rng.integers(0, len(nbrs)))]]
    while len(nodes) < n_steps:
        prev, cur = nodes[-2], nodes[-1]
        d_in = (cur[0] - prev[0], cur[1] - prev[1])
        options, weights = [], []
        for nxt in _neighbours(cur, n_lines):
            d_out = (nxt[0] - cur[0], nxt[1] - cur[1])
            if d_out == (-d_in[0], -d_in[1]):
                continue
            cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
            kind = 0 if cross == 0 else (1 if cross < 0 else 2)
            options.append(nxt)
            weights.append(TURN_WEIGHTS[kind])
        if not options:
            options, weights = [prev], [1.0]
        w = np.array(weights) / sum(weights)
        nodes.append(options[int(rng.choice(len(options), p=w))])
    return nodes


def _neighbours(n: Node, n_lines: int) -> list[Node]:
    i, j = n
    out = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
    return [(a, b) for a, b in out if 0 <= a < n_lines and 0 <= b < n_lines]


def plan_route(
    rng: np.random.Generator,
    lines: np.ndarray,
    lane_m: float,
    duration_s: float,
    speed_range: tuple[float, float],
) -> Route:
    """A random drive of at least `duration_s` seconds on the street grid.

    Args:
        rng: randomness for the walk, the start point, speeds and wander.
        lines: (L,) street centre-line coordinates (m), the same along x and y.
        lane_m: lane centre offset from the street centre line (m), to the right.
        duration_s: minimum duration (s).
        speed_range: (min, max) cruise speed on straight streets (m/s).
    """
    pitch = float(lines[1] - lines[0]) if len(lines) > 1 else 50.0
    n_steps = int(duration_s * speed_range[1] / pitch) + 4
    while True:
        nodes = walk(rng, len(lines), n_steps)
        route = _drive(rng, nodes, lines, lane_m, speed_range)
        if route.duration >= duration_s:
            return route
        n_steps *= 2


def _drive(
    rng: np.random.Generator, nodes: list[Node], lines: np.ndarray, lane_m: float,
    speed_range: tuple[float, float],
) -> Route:
    pos = [np.array([lines[i], lines[j]], float) for i, j in nodes]
    dirs = [(b - a) / np.linalg.norm(b - a) for a, b in zip(pos[:-1], pos[1:], strict=True)]
    start_frac = float(rng.uniform(0.25, 0.6))
    pts: list[np.ndarray] = []
    cruise: list[np.ndarray] = []
    node_idx: list[int] = []  # dense index at which each node is passed
    cur = pos[0] + lane_m * _right(dirs[0]) + start_frac * (pos[1] - pos[0])
    v_cruise = [float(rng.uniform(*speed_range)) for _ in dirs]
    for k in range(len(dirs) - 1):
        d_in, d_out = dirs[k], dirs[k + 1]
        corner = pos[k + 1] + lane_m * _right(d_in)
        cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
        if abs(cross) < 1e-9:
            seg = _line(cur, corner)
            pts.append(seg)
            cruise.append(np.full(len(seg), v_cruise[k]))
            node_idx.append(sum(len(p) for p in pts))
            cur = corner
            continue
        corner = corner + lane_m * _right(d_out)
        r = R_RIGHT_M if cross < 0 else R_LEFT_M
        t_in, t_out = corner - r * d_in, corner + r * d_out
        seg = _line(cur, t_in)
        pts.append(seg)
        cruise.append(np.full(len(seg), v_cruise[k]))
        side = _right(d_in) if cross < 0 else -_right(d_in)
        centre = t_in + r * side
        arc = _arc(centre, t_in, t_out, r, cross < 0)
        node_idx.append(sum(len(p) for p in pts) + len(arc) // 2)
        pts.append(arc)
        cruise.append(np.full(len(arc), min(v_cruise[k], v_cruise[k + 1])))
        cur = t_out
    seg = _line(cur, pos[-1] + lane_m * _right(dirs[-1]))
    pts.append(seg)
    cruise.append(np.full(len(seg), v_cruise[-1]))
    node_idx.append(sum(len(p) for p in pts) - 1)
    base = np.concatenate(pts)
    v_max = np.concatenate(cruise)
    step = np.linalg.norm(np.diff(base, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    tangent = np.gradient(base, s, axis=0)
    psi_base = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    # lateral wander of a driver keeping the lane: two slow sinusoids, a few decimetres
    lam = rng.uniform((60.0, 20.0), (120.0, 40.0))
    amp = rng.uniform((0.1, 0.03), (0.25, 0.1))
    phase = rng.uniform(0.0, 2 * np.pi, 2)
    wander = (amp[None, :] * np.sin(2 * np.pi * s[:, None] / lam[None, :] + phase)).sum(1)
    normal = np.stack([np.sin(psi_base), -np.cos(psi_base)], axis=1)
    xy = base + wander[:, None] * normal
    d = np.gradient(xy, s, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    curvature = np.abs(np.gradient(psi_base, s))
    with np.errstate(divide="ignore"):
        v_lim = np.minimum(v_max, np.sqrt(A_LAT / np.maximum(curvature, 1e-9)))
    v = _speed_profile(v_lim, step, float(rng.uniform(4.0, 7.0)))
    dt = step / (0.5 * (v[1:] + v[:-1]))
    t = np.concatenate([[0.0], np.cumsum(dt)])
    # the first node lies behind the start point
    first_t = -start_frac * float(np.linalg.norm(pos[1] - pos[0])) / max(v[0], 1.0)
    node_t = np.array([first_t] + [t[min(i, len(t) - 1)] for i in node_idx])
    return Route(xy, heading, t, tuple(nodes), node_t)


def _line(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / DS_M)))
    u = np.arange(n)[:, None] / n
    return a[None, :] + u * (b - a)[None, :]


def _arc(c: np.ndarray, a: np.ndarray, b: np.ndarray, r: float, clockwise: bool) -> np.ndarray:
    th0 = np.arctan2(a[1] - c[1], a[0] - c[0])
    th1 = np.arctan2(b[1] - c[1], b[0] - c[0])
    sweep = (th1 - th0) % (2 * np.pi)
    if clockwise:
        sweep -= 2 * np.pi
    n = max(2, int(np.ceil(abs(sweep) * r / DS_M)))
    th = th0 + sweep * np.arange(n) / n
    return c[None, :] + r * np.stack([np.cos(th), np.sin(th)], axis=1)


def _speed_profile(v_lim: np.ndarray, step: np.ndarray, v0: float) -> np.ndarray:
    """Speeds under `v_lim` with bounded acceleration (forward pass) and braking (backward).

    The passes are sequential, so they run over Python floats: the same double arithmetic
    as over numpy scalars (identical speeds, so identical towns), without a numpy scalar
    per step (the passes were most of the 48 candidate drives' planning time).
    """
    v = v_lim.tolist()
    ds = step.tolist()
    v[0] = min(v[0], v0)
    for i in range(1, len(v)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * A_ACC * ds[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * A_DEC * ds[i]))
    return np.maximum(np.array(v, dtype=np.float64), 0.5)
