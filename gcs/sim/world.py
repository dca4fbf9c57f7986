"""Indoor scenes as data: textured rectangles, the known target, and fast geometric queries.

Every scenario is built by :func:`make_world` from a name and a seed, deterministically. The world
frame W is the station's: origin at the take-off point on the floor (floor at ``z = 0``), x
forward along the start heading, y left, z up; ceilings are 2.5 m high.

All scenarios start the same way, as the paper's strategy (§7) does: the drone takes off *facing
the known target*, a checkerboard poster hung on the wall 1.6 m ahead of the start pose (wall plane
``x = 1.6``), centred at camera height 1 m. The flight path does not go through it: the corridor the
drone must follow leaves the start to its right (towards −y), so after take-off it turns clockwise
(seen from above) until it sees the traversable path, then follows it. ``World.path_W`` is that path
as a centre-line polyline for anyone who wants to fly it (tests, the vision helpers, eval).

Surfaces are rectangles ``p0 + a·u + b·v`` (a, b ∈ [0, 1], ``u ⟂ v``), each with its own
texture image whose column axis runs along ``u`` and row axis along ``v``; they are two-sided.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from gcs.errors import SimError

# New scenarios go at the end: a scenario's index seeds its randomness, so the others stay as they were.
SCENARIOS: tuple[str, ...] = ("corridor", "office", "l_turn", "t_junction", "dead_end", "door")

CEILING_HEIGHT_M = 2.5
TEXELS_PER_M = 100.0  # wall/floor texture resolution: 1 cm texels
TARGET_WALL_X_M = 1.6  # the wall the drone faces at take-off, with the target on it
TARGET_CENTRE_Z_M = 1.0  # camera height after take-off
TARGET_SQUARE_M = 0.075  # checker square; 8 × 6 squares = 0.6 × 0.45 m, 7 × 5 inner corners
TARGET_SQUARES = (8, 6)
TARGET_MARGIN_M = 0.05  # white border round the board so the outer squares have corners
TARGET_TEXELS_PER_M = 400.0
_CORRIDOR_X = (-0.6, TARGET_WALL_X_M)  # the start corridor's walls: 2.2 m wide, start 0.6 m off one


@dataclass(frozen=True)
class Surface:
    """One textured rectangle of the world.

    Attributes:
        name: what it is (``"wall"``, ``"floor"``, ``"target"``, ...), for debugging and tests.
        p0_W: (3,) one corner [m] in W.
        u_W: (3,) edge vector from ``p0_W`` along the texture's columns [m].
        v_W: (3,) edge vector from ``p0_W`` along the texture's rows [m], perpendicular to ``u_W``.
        texture: (rows, cols, 3) uint8 BGR image covering the rectangle.
        featureless: True for a uniform surface without corners.
    """

    name: str
    p0_W: np.ndarray
    u_W: np.ndarray
    v_W: np.ndarray
    texture: np.ndarray
    featureless: bool = False

    @property
    def corners_W(self) -> np.ndarray:
        """(4, 3) corners [m] in order p0, p0+u, p0+u+v, p0+v."""
        return np.array([self.p0_W, self.p0_W + self.u_W, self.p0_W + self.u_W + self.v_W, self.p0_W + self.v_W])

    @property
    def normal_W(self) -> np.ndarray:
        """(3,) unit normal ``u × v / |u × v|``."""
        n = np.cross(self.u_W, self.v_W)
        return n / np.linalg.norm(n)


@dataclass(frozen=True)
class World:
    """A scene: surfaces, the known target and the free path.

    Attributes:
        name: scenario name.
        seed: the seed it was built from.
        surfaces: the textured rectangles.
        target_corners_W: (N, 3) the target's inner checkerboard corners [m] in W, row by row
            (rows top to bottom, within a row left to right as seen from the start pose).
        target_corners_board_m: (N, 2) the same corners on the board [m]: x right, y down, from
            the top-left inner corner.
        path_W: (K, 3) centre line of the traversable path at 1 m height, from the start.
    """

    name: str
    seed: int
    surfaces: tuple[Surface, ...]
    target_corners_W: np.ndarray
    target_corners_board_m: np.ndarray
    path_W: np.ndarray
    _p0: np.ndarray = field(init=False, repr=False, compare=False)
    _u_hat: np.ndarray = field(init=False, repr=False, compare=False)
    _v_hat: np.ndarray = field(init=False, repr=False, compare=False)
    _u_len: np.ndarray = field(init=False, repr=False, compare=False)
    _v_len: np.ndarray = field(init=False, repr=False, compare=False)
    _n: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        p0 = np.array([s.p0_W for s in self.surfaces], dtype=float).reshape(-1, 3)
        u = np.array([s.u_W for s in self.surfaces], dtype=float).reshape(-1, 3)
        v = np.array([s.v_W for s in self.surfaces], dtype=float).reshape(-1, 3)
        u_len = np.linalg.norm(u, axis=1)
        v_len = np.linalg.norm(v, axis=1)
        if np.any(u_len <= 0) or np.any(v_len <= 0):
            raise SimError("a surface has a zero-length edge")
        if np.any(np.abs(np.sum(u * v, axis=1)) > 1e-9 * u_len * v_len):
            raise SimError("surfaces must be rectangles: u_W ⟂ v_W")
        n = np.cross(u, v)
        for name, value in (
            ("_p0", p0), ("_u_hat", u / u_len[:, None]), ("_v_hat", v / v_len[:, None]),
            ("_u_len", u_len), ("_v_len", v_len), ("_n", n / np.linalg.norm(n, axis=1, keepdims=True)),
        ):
            object.__setattr__(self, name, value)

    def ray_cast(self, origins_W: np.ndarray, dirs_W: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Distance along each ray to the first surface it hits.

        Args:
            origins_W: (N, 3) ray origins [m] in W.
            dirs_W: (N, 3) ray directions in W (need not be unit; range is along the unit ray).
            chunk: rays processed at once (memory N·M per chunk).

        Returns:
            (N,) range [m] along the unit direction; ``inf`` where nothing is hit.
        """
        origins_W = np.atleast_2d(np.asarray(origins_W, dtype=float))
        dirs_W = np.atleast_2d(np.asarray(dirs_W, dtype=float))
        dirs_W = dirs_W / np.linalg.norm(dirs_W, axis=1, keepdims=True)
        out = np.full(len(origins_W), np.inf)
        for start in range(0, len(origins_W), chunk):
            o = origins_W[start : start + chunk]
            d = dirs_W[start : start + chunk]
            denom = d @ self._n.T  # (n, M)
            rel = np.einsum("mk,mk->m", self._p0, self._n)[None, :] - o @ self._n.T
            with np.errstate(divide="ignore", invalid="ignore"):
                t = rel / denom
            t[~(np.abs(denom) > 1e-12) | ~(t > 1e-9)] = np.inf
            t_finite = np.where(np.isfinite(t), t, 0.0)
            hit = o[:, None, :] + t_finite[..., None] * d[:, None, :] - self._p0[None]  # (n, M, 3)
            a = np.einsum("nmk,mk->nm", hit, self._u_hat)
            b = np.einsum("nmk,mk->nm", hit, self._v_hat)
            inside = (a >= 0) & (a <= self._u_len) & (b >= 0) & (b <= self._v_len)
            t[~inside] = np.inf
            out[start : start + chunk] = t.min(axis=1) if t.shape[1] else np.inf
        return out

    def distance_to_surfaces(self, point_W_m: np.ndarray) -> float:
        """Euclidean distance [m] from a point to the nearest surface (for collision checks).

        Args:
            point_W_m: (3,) point in W [m].
        """
        rel = np.asarray(point_W_m, dtype=float)[None, :] - self._p0
        a = np.clip(np.sum(rel * self._u_hat, axis=1), 0.0, self._u_len)
        b = np.clip(np.sum(rel * self._v_hat, axis=1), 0.0, self._v_len)
        closest = a[:, None] * self._u_hat + b[:, None] * self._v_hat
        return float(np.sqrt(np.min(np.sum((rel - closest) ** 2, axis=1)))) if len(rel) else float("inf")


def make_world(name: str, seed: int) -> World:
    """Build a scenario.

    Args:
        name: one of :data:`SCENARIOS`.
        seed: texture and layout randomness; the same seed gives identical arrays.

    Raises:
        SimError: unknown scenario name.
    """
    builders: dict[str, Callable[[_Builder], np.ndarray]] = {
        "corridor": _corridor,
        "office": _office,
        "l_turn": _l_turn,
        "t_junction": _t_junction,
        "dead_end": _dead_end,
        "door": _door,
    }
    if name not in builders:
        raise SimError(f"unknown scenario {name!r}; expected one of {', '.join(SCENARIOS)}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, SCENARIOS.index(name)])
    builder = _Builder(rng)
    path_W = builders[name](builder)
    corners_W, corners_board = builder.target()
    return World(name, int(seed), tuple(builder.surfaces), corners_W, corners_board, path_W)


# --- textures -----------------------------------------------------------------------------------


def _random_colour(rng: np.random.Generator, low: int = 20, high: int = 235) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(low, high, size=3))


def _textured(rng: np.random.Generator, rows: int, cols: int, base: tuple[int, int, int], density: float) -> np.ndarray:
    """A surface texture rich in corners: rectangles, checker patches, discs, posters.

    Args:
        density: shapes per square metre.
    """
    image = np.empty((rows, cols, 3), np.uint8)
    image[:] = base
    area_m2 = rows * cols / TEXELS_PER_M**2
    for _ in range(max(1, int(rng.poisson(density * area_m2)))):
        kind = rng.random()
        x, y = int(rng.integers(0, cols)), int(rng.integers(0, rows))
        w, h = (int(s) for s in rng.integers(6, 45, size=2))
        colour = _random_colour(rng)
        if kind < 0.6:
            cv2.rectangle(image, (x, y), (x + w, y + h), colour, -1)
        elif kind < 0.75:
            cv2.circle(image, (x, y), max(3, w // 3), colour, -1)
        elif kind < 0.9:  # small checker patch
            cell = int(rng.integers(4, 10))
            other = _random_colour(rng)
            for i in range(4):
                for j in range(4):
                    cv2.rectangle(image, (x + i * cell, y + j * cell), (x + (i + 1) * cell, y + (j + 1) * cell),
                                  colour if (i + j) % 2 else other, -1)
        else:  # a poster: frame, picture block, text-like stripes
            pw, ph = int(rng.integers(30, 70)), int(rng.integers(40, 90))
            cv2.rectangle(image, (x, y), (x + pw, y + ph), (245, 245, 245), -1)
            cv2.rectangle(image, (x + 4, y + 4), (x + pw - 4, y + ph // 2), colour, -1)
            for k in range(ph // 2 + 6, ph - 4, 6):
                cv2.rectangle(image, (x + 5, y + k), (x + 5 + int(rng.integers(8, pw - 8)), y + k + 2), (40, 40, 40), -1)
    return image


def _wall_texture(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    base = tuple(int(c) for c in rng.integers(150, 215, size=3))
    image = _textured(rng, rows, cols, base, density=7.0)
    cv2.rectangle(image, (0, rows - 10), (cols, rows), (60, 60, 70), -1)  # skirting board
    if cols >= 120 and rng.random() < 0.5:  # a closed door with its frame and handle
        x = int(rng.integers(5, cols - 100))
        top = rows - 210
        colour = _random_colour(rng, 60, 180)
        cv2.rectangle(image, (x - 6, top - 6), (x + 96, rows), (235, 235, 235), -1)
        cv2.rectangle(image, (x, top), (x + 90, rows), colour, -1)
        cv2.rectangle(image, (x + 10, top + 15), (x + 80, top + 90), tuple(c // 2 for c in colour), 2)
        cv2.rectangle(image, (x + 74, top + 100), (x + 84, top + 106), (30, 30, 30), -1)
    return image


def _floor_texture(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    base = tuple(int(c) for c in rng.integers(70, 130, size=3))
    image = _textured(rng, rows, cols, base, density=5.0)
    for k in range(0, max(rows, cols), 50):  # tile joints every 0.5 m
        cv2.line(image, (k, 0), (k, rows), (40, 40, 40), 1)
        cv2.line(image, (0, k), (cols, k), (40, 40, 40), 1)
    return image


def _ceiling_texture(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    image = _textured(rng, rows, cols, (200, 205, 205), density=2.0)
    for k in range(0, max(rows, cols), 60):  # suspended ceiling grid
        cv2.line(image, (k, 0), (k, rows), (120, 120, 120), 2)
        cv2.line(image, (0, k), (cols, k), (120, 120, 120), 2)
    for _ in range(max(1, rows * cols // 40000)):
        x, y = int(rng.integers(0, cols)), int(rng.integers(0, rows))
        cv2.rectangle(image, (x, y), (x + 60, y + 30), (250, 252, 252), -1)  # light panel
    return image


def _target_texture() -> tuple[np.ndarray, float, float]:
    """The checkerboard poster; returns the image and its size [m]."""
    sq = int(round(TARGET_SQUARE_M * TARGET_TEXELS_PER_M))
    margin = int(round(TARGET_MARGIN_M * TARGET_TEXELS_PER_M))
    nx, ny = TARGET_SQUARES
    image = np.full((ny * sq + 2 * margin, nx * sq + 2 * margin, 3), 245, np.uint8)
    for i in range(nx):
        for j in range(ny):
            if (i + j) % 2 == 0:
                image[margin + j * sq : margin + (j + 1) * sq, margin + i * sq : margin + (i + 1) * sq] = 15
    return image, image.shape[1] / TARGET_TEXELS_PER_M, image.shape[0] / TARGET_TEXELS_PER_M


# --- geometry builders --------------------------------------------------------------------------


@dataclass
class _Builder:
    """Collects surfaces; walls are split into panels of at most 3 m (mipmap level per panel)."""

    rng: np.random.Generator
    surfaces: list[Surface] = field(default_factory=list)
    panel_m: float = 3.0

    def rect(self, name: str, p0, u, v, texture_fn, featureless: bool = False) -> None:
        p0, u, v = (np.asarray(a, dtype=float) for a in (p0, u, v))
        cols = max(2, int(round(np.linalg.norm(u) * TEXELS_PER_M)))
        rows = max(2, int(round(np.linalg.norm(v) * TEXELS_PER_M)))
        self.surfaces.append(Surface(name, p0, u, v, texture_fn(self.rng, rows, cols), featureless))

    def wall(self, axis: str, c: float, s0: float, s1: float, facing: float,
             gaps: tuple[tuple[float, float], ...] = (), featureless: bool = False) -> None:
        """A full-height wall in the plane ``axis = c`` over ``s0..s1`` of the other horizontal axis.

        Args:
            facing: +1 or −1, the side (along ``axis``) where the free space is; the texture reads
                left-to-right from there.
            gaps: openings ``(a, b)`` along the wall, full height.
        """
        lo, hi = min(s0, s1), max(s0, s1)
        cuts = [lo]
        for a, b in sorted(gaps):
            cuts += [a, b]
        cuts.append(hi)
        texture = _plain_texture if featureless else _wall_texture
        for a, b in zip(cuts[::2], cuts[1::2]):
            if b - a < 1e-6:
                continue
            n = max(1, int(np.ceil((b - a) / self.panel_m - 1e-9)))
            edges = np.linspace(a, b, n + 1)
            for e0, e1 in zip(edges[:-1], edges[1:]):
                # u runs to the right of a viewer on the free side, so textures are not mirrored
                if axis == "x":  # plane x = c
                    start, end = (e1, e0) if facing < 0 else (e0, e1)
                    p0 = [c, start, CEILING_HEIGHT_M]
                    u = [0.0, end - start, 0.0]
                else:  # plane y = c
                    start, end = (e0, e1) if facing < 0 else (e1, e0)
                    p0 = [start, c, CEILING_HEIGHT_M]
                    u = [end - start, 0.0, 0.0]
                self.rect("wall", p0, u, [0.0, 0.0, -CEILING_HEIGHT_M], texture, featureless)

    def floor_and_ceiling(self, x0: float, x1: float, y0: float, y1: float) -> None:
        """Floor and ceiling over the box ``[x0, x1] × [y0, y1]``, in panels of at most 3 m."""
        xs = np.linspace(x0, x1, max(1, int(np.ceil((x1 - x0) / self.panel_m - 1e-9))) + 1)
        ys = np.linspace(y0, y1, max(1, int(np.ceil((y1 - y0) / self.panel_m - 1e-9))) + 1)
        for a0, a1 in zip(xs[:-1], xs[1:]):
            for b0, b1 in zip(ys[:-1], ys[1:]):
                self.rect("floor", [a0, b0, 0.0], [a1 - a0, 0, 0], [0, b1 - b0, 0], _floor_texture)
                self.rect("ceiling", [a0, b0, CEILING_HEIGHT_M], [a1 - a0, 0, 0], [0, b1 - b0, 0], _ceiling_texture)

    def box(self, x0: float, y0: float, sx: float, sy: float, sz: float) -> None:
        """A solid box standing on the floor (desk, crate): its top and four sides."""
        x1, y1 = x0 + sx, y0 + sy
        self.rect("box", [x0, y0, sz], [sx, 0, 0], [0, sy, 0], _box_texture)
        self.rect("box", [x0, y0, sz], [sx, 0, 0], [0, 0, -sz], _box_texture)
        self.rect("box", [x1, y1, sz], [-sx, 0, 0], [0, 0, -sz], _box_texture)
        self.rect("box", [x0, y1, sz], [0, -sy, 0], [0, 0, -sz], _box_texture)
        self.rect("box", [x1, y0, sz], [0, sy, 0], [0, 0, -sz], _box_texture)

    def door_leaf(self, edges_xy: tuple[np.ndarray, np.ndarray], height_m: float, thickness_m: float) -> None:
        """A door leaf standing on the floor between ``edges_xy`` = (hinge, free edge) (x, y of its
        centre plane [m]): its two faces, its free edge and its top."""
        hinge, edge = (np.asarray(e, dtype=float) for e in edges_xy)
        along = edge - hinge
        width_m = float(np.linalg.norm(along))
        normal = np.array([-along[1], along[0]]) / width_m * (0.5 * thickness_m)
        for side in (+1.0, -1.0):
            start, end = (hinge + side * normal, edge + side * normal)
            if side > 0:  # u runs to the right of a viewer facing the face: textures not mirrored
                start, end = end, start
            self.rect("door", [*start, height_m], [*(end - start), 0.0], [0.0, 0.0, -height_m], _door_texture)
        self.rect("door", [*(edge - normal), height_m], [*(2.0 * normal), 0.0], [0.0, 0.0, -height_m], _box_texture)
        self.rect("door", [*(hinge - normal), height_m], [*along, 0.0], [*(2.0 * normal), 0.0], _box_texture)

    def alcove(self, axis: str, c: float, a: float, b: float, depth: float) -> None:
        """A side opening: a recess behind the gap ``(a, b)`` of wall ``axis = c``, ``depth`` deep
        (signed: the recess lies towards ``c + depth``)."""
        far = c + depth
        lo, hi = sorted((c, far))
        if axis == "x":
            self.wall("x", far, a, b, facing=-np.sign(depth))
            self.wall("y", a, lo, hi, facing=+1)
            self.wall("y", b, lo, hi, facing=-1)
            self.floor_and_ceiling(lo, hi, a, b)
        else:
            self.wall("y", far, a, b, facing=-np.sign(depth))
            self.wall("x", a, lo, hi, facing=+1)
            self.wall("x", b, lo, hi, facing=-1)
            self.floor_and_ceiling(a, b, lo, hi)

    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """Hang the checkerboard 1 cm proud of the wall ahead of the start; its inner corners."""
        image, width_m, height_m = _target_texture()
        x = TARGET_WALL_X_M - 0.01
        p0 = np.array([x, width_m / 2, TARGET_CENTRE_Z_M + height_m / 2])  # top-left seen from start
        u = np.array([0.0, -width_m, 0.0])
        v = np.array([0.0, 0.0, -height_m])
        self.surfaces.append(Surface("target", p0, u, v, image))
        nx, ny = TARGET_SQUARES
        gx, gy = np.meshgrid(np.arange(1, nx), np.arange(1, ny))
        board = np.column_stack([gx.ravel(), gy.ravel()]) * TARGET_SQUARE_M - TARGET_SQUARE_M
        on_poster = board + TARGET_MARGIN_M + TARGET_SQUARE_M
        corners_W = p0 + on_poster[:, :1] * u / width_m + on_poster[:, 1:] * v / height_m
        return corners_W, board


def _plain_texture(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    return np.full((rows, cols, 3), 232, np.uint8)


def _box_texture(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    return _textured(rng, rows, cols, tuple(int(c) for c in rng.integers(60, 200, size=3)), density=12.0)


def _path(*points_xy: tuple[float, float]) -> np.ndarray:
    return np.array([[x, y, 1.0] for x, y in points_xy])


_MID_X = 0.5 * (_CORRIDOR_X[0] + _CORRIDOR_X[1])


def _start_corridor(b: _Builder, y_end: float, x_gaps=(), front_gaps=(), end_wall: bool = True,
                    end_featureless: bool = False) -> None:
    """The corridor every scenario starts in: x ∈ [−0.6, 1.6], running from y = 1 to ``y_end``."""
    xa, xb = _CORRIDOR_X
    b.wall("x", xb, 1.0, y_end, facing=-1, gaps=tuple(front_gaps))
    b.wall("x", xa, 1.0, y_end, facing=+1, gaps=tuple(x_gaps))
    b.wall("y", 1.0, xa, xb, facing=-1)
    if end_wall:
        b.wall("y", y_end, xa, xb, facing=+1, featureless=end_featureless)
    b.floor_and_ceiling(xa, xb, y_end, 1.0)


def _alcove_at(b: _Builder, rng_y: float, side: str) -> tuple[float, float]:
    """An alcove 1.2 m wide centred near ``rng_y`` on the back (x = −0.6) or front (x = 1.6) wall."""
    centre = rng_y + float(b.rng.uniform(-1.0, 1.0))
    gap = (centre - 0.6, centre + 0.6)
    if side == "back":
        b.alcove("x", _CORRIDOR_X[0], gap[0], gap[1], depth=-1.5)
    else:
        b.alcove("x", _CORRIDOR_X[1], gap[0], gap[1], depth=+1.5)
    return gap


def _corridor(b: _Builder) -> np.ndarray:
    y_end = -18.0
    back = [_alcove_at(b, -5.0, "back"), _alcove_at(b, -13.0, "back")]
    front = [_alcove_at(b, -9.0, "front")]
    _start_corridor(b, y_end, x_gaps=back, front_gaps=front)
    return _path((0.0, 0.0), (_MID_X, -1.0), (_MID_X, y_end + 1.0))


def _dead_end(b: _Builder) -> np.ndarray:
    y_end = -12.0
    _start_corridor(b, y_end, x_gaps=[_alcove_at(b, -5.0, "back")], end_featureless=True)
    return _path((0.0, 0.0), (_MID_X, -1.0), (_MID_X, y_end + 1.0))


def _l_turn(b: _Builder) -> np.ndarray:
    xa, xb = _CORRIDOR_X
    y_turn, width, x_end = -8.0, xb - xa, -10.0
    _start_corridor(b, y_turn - width, x_gaps=[(y_turn - width, y_turn)], end_wall=True)
    b.wall("y", y_turn, x_end, xa, facing=-1)
    b.wall("y", y_turn - width, x_end, xa, facing=+1)
    b.wall("x", x_end, y_turn - width, y_turn, facing=+1)
    b.floor_and_ceiling(x_end, xa, y_turn - width, y_turn)
    return _path((0.0, 0.0), (_MID_X, -1.0), (_MID_X, y_turn - width / 2), (x_end + 1.0, y_turn - width / 2))


def _t_junction(b: _Builder) -> np.ndarray:
    xa, xb = _CORRIDOR_X
    y_cross, width, x_left, x_right = -8.0, xb - xa, 10.0, -8.0
    y_far = y_cross - width
    _start_corridor(b, y_cross, end_wall=False)
    b.wall("y", y_far, x_right, x_left, facing=+1)
    b.wall("y", y_cross, x_right, xa, facing=-1)
    b.wall("y", y_cross, xb, x_left, facing=-1)
    b.wall("x", x_right, y_far, y_cross, facing=+1)
    b.wall("x", x_left, y_far, y_cross, facing=-1)
    b.floor_and_ceiling(x_right, x_left, y_far, y_cross)
    return _path((0.0, 0.0), (_MID_X, -1.0), (_MID_X, y_cross - width / 2), (x_right + 1.0, y_cross - width / 2))


DOOR_LEAF_WIDTH_M = 0.85  # the leaf, hinge to free edge
DOOR_LEAF_HEIGHT_M = 2.0
DOOR_LEAF_THICKNESS_M = 0.04
DOOR_OPENING_RAD = (np.radians(45.0), np.radians(90.0))  # how far the leaf stands open, from the wall
_DOORWAY_M = DOOR_LEAF_WIDTH_M + 0.05  # the frame's clear width


def door_leaf_edges_W(hinge_xy: tuple[float, float], opening_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """The leaf's centre plane at floor level: ``(hinge, free edge)``, each (2,) x, y [m] in W.

    The leaf is hinged at ``hinge_xy`` on the wall ``x = 1.6`` and closes the doorway that runs from
    the hinge towards +y; open by ``opening_rad`` from the wall, it stands in the corridor (−x).
    """
    hinge = np.asarray(hinge_xy, dtype=float)
    return hinge, hinge + DOOR_LEAF_WIDTH_M * np.array([-np.sin(opening_rad), np.cos(opening_rad)])


def _door(b: _Builder) -> np.ndarray:
    """The paper's Fig. 5: a corridor with an open door leaf swung into it, a passage beside it.

    The doorway is in the corridor's left wall (``x = 1.6``, on the left of a drone flying down the
    corridor towards −y), with a small room behind it; the leaf is hinged on the doorway's far jamb
    and stands open into the corridor by 45–90° (per seed), its free edge towards the start, so the
    drone meets its face and passes between its edge and the right wall. The leaf is a slab: both
    faces textured like the walls, its free edge and top.
    """
    xa, xb = _CORRIDOR_X
    y_end = -14.0
    hinge_y = -7.0 + float(b.rng.uniform(-1.0, 1.0))
    opening_rad = float(b.rng.uniform(*DOOR_OPENING_RAD))
    doorway = (hinge_y, hinge_y + _DOORWAY_M)
    b.alcove("x", xb, doorway[0], doorway[1], depth=+2.0)
    _start_corridor(b, y_end, x_gaps=[_alcove_at(b, -11.0, "back")], front_gaps=[doorway])
    lintel_m = CEILING_HEIGHT_M - DOOR_LEAF_HEIGHT_M - 0.05  # the wall over the doorway
    b.rect("wall", [xb, doorway[1], CEILING_HEIGHT_M], [0.0, -_DOORWAY_M, 0.0], [0.0, 0.0, -lintel_m], _lintel_texture)
    b.door_leaf(door_leaf_edges_W((xb, hinge_y), opening_rad), DOOR_LEAF_HEIGHT_M, DOOR_LEAF_THICKNESS_M)
    # the passage: between the leaf's free edge and the right wall, where the leaf stands out most
    _, edge = door_leaf_edges_W((xb, hinge_y), opening_rad)
    x_pass = 0.5 * (xa + edge[0] - DOOR_LEAF_THICKNESS_M)
    return _path((0.0, 0.0), (_MID_X, -1.0), (_MID_X, edge[1] + 2.0), (x_pass, edge[1] + 0.5),
                 (x_pass, hinge_y - 0.5), (_MID_X, hinge_y - 2.0), (_MID_X, y_end + 1.0))


def _lintel_texture(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    image = _textured(rng, rows, cols, tuple(int(c) for c in rng.integers(150, 215, size=3)), density=7.0)
    cv2.rectangle(image, (0, rows - 6), (cols, rows), (235, 235, 235), -1)  # the frame's head
    return image


def _door_texture(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    """A door leaf's face: its paint, the clutter of a used door (notices, stickers), two panels
    and a handle, so that it has corners to track like the walls."""
    colour = _random_colour(rng, 60, 180)
    image = _textured(rng, rows, cols, colour, density=9.0)
    dark = tuple(c // 2 for c in colour)
    cv2.rectangle(image, (8, 8), (cols - 8, rows // 2 - 8), dark, 2)
    cv2.rectangle(image, (8, rows // 2 + 8), (cols - 8, rows - 8), dark, 2)
    cv2.rectangle(image, (cols - 16, rows // 2 - 4), (cols - 6, rows // 2 + 4), (30, 30, 30), -1)
    return image


def _office(b: _Builder) -> np.ndarray:
    """A 6 m × 5 m room; the target on the wall ahead; desks and boxes away from the start."""
    x0, x1, y0, y1 = -4.4, TARGET_WALL_X_M, -4.0, 1.0
    b.wall("x", x1, y0, y1, facing=-1)
    b.wall("x", x0, y0, y1, facing=+1)
    b.wall("y", y1, x0, x1, facing=-1)
    b.wall("y", y0, x0, x1, facing=+1)
    b.floor_and_ceiling(x0, x1, y0, y1)
    # desks against the far walls, boxes scattered; all kept out of a 1.2 m disc round the start
    # and out of the view cone to the target
    b.box(x0 + 0.05, y0 + 0.6 + float(b.rng.uniform(0, 0.6)), 0.7, 1.4, 0.75)
    b.box(x0 + 1.2 + float(b.rng.uniform(0, 0.8)), y0 + 0.05, 1.4, 0.7, 0.75)
    placed = 0
    while placed < 5:
        sx, sy, sz = (float(s) for s in b.rng.uniform(0.3, 0.6, size=3))
        cx, cy = float(b.rng.uniform(x0 + 0.3, x1 - 0.3 - sx)), float(b.rng.uniform(y0 + 0.3, y1 - 0.3 - sy))
        if np.hypot(cx + sx / 2, cy + sy / 2) < 1.5 or (cx + sx > -0.2 and abs(cy + sy / 2) < 1.2):
            continue
        b.box(cx, cy, sx, sy, sz)
        placed += 1
    return _path((0.0, 0.0), (-1.0, -1.5), (-3.0, -1.5))
