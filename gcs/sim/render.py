"""The simulated front camera: a rendered, distorted, noisy image with the green laser dot.

How a frame is made (everything that does not depend on the pose is precomputed):

1. Each textured rectangle of the :class:`~gcs.sim.world.World` is clipped against the near plane
   and drawn into an *undistorted* pinhole canvas slightly larger than the image (so that the
   barrel-distorted image's corners are covered): a homography maps the texture (at a mipmap level
   chosen from the rectangle's nearest depth) into the rectangle's bounding box only, and a
   z-buffer of inverse depth decides visibility. For a plane, ``1/z`` is affine in undistorted
   pixel coordinates, so the z-buffer is exact per pixel.
2. One ``cv2.remap`` with precomputed maps applies the lens distortion: the output pixel ``(u, v)``
   samples the canvas where :func:`gcs.geometry.undistort_normalized` sends it, so a pixel's content
   is the surface point that :func:`gcs.geometry.project` maps there. The inverse-depth buffer is
   remapped the same way (linear interpolation of an affine function is exact inside a surface;
   only pixels straddling an occlusion edge get a blend).
3. Vignetting (a fixed radial gain), the laser dot, then sensor noise (deterministic from the seed
   and the frame index).

The laser: a ray parallel to the optical axis, ``laser.baseline_m`` below the camera centre (in C:
origin ``(0, h, 0)``, direction ``+z``). Where it hits within ``laser.max_range_m`` and the hit is
visible from the camera, a green Gaussian spot is blended in at the hit's projected pixel.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from gcs.config import CameraConfig, LaserConfig
from gcs.geometry import camera_mount, project, quat_to_rotation, undistort_normalized
from gcs.sim.world import World

NEAR_M = 0.02  # near clipping plane
VIGNETTE_CORNER_GAIN = 0.75  # brightness at the image corners relative to the centre
NOISE_SIGMA_DN = 2.0  # sensor noise, digital numbers (of 255)
LASER_SIGMA_PX = 1.6  # spot radius (Gaussian σ); the camera blooms a mm-sized spot to a few px
LASER_PEAK_ALPHA = 0.92
LASER_BGR = np.array([60.0, 255.0, 90.0])  # green-dominant, not white
_NOISE_BANKS = 4
_NOISE_PAD_PX = 32
_MAX_MIP_LEVEL = 4
_TEXTURE_PAD_PX = 2


@dataclass(frozen=True)
class Render:
    """One rendered camera frame and its truth.

    Attributes:
        image: (360, 640, 3) uint8 BGR, distorted like the real lens.
        laser_pixel: (x, y) sub-pixel position of the laser dot in the distorted image, or None
            when no dot is drawn (no hit, beyond range, hidden, or outside the image).
        laser_range_m: true range along the laser ray [m]; nan beyond ``max_range_m`` or no hit.
        depth_fn: makes :attr:`depth_m` (on first access: the flights of ``gcs eval`` never ask).
    """

    image: np.ndarray
    laser_pixel: tuple[float, float] | None
    laser_range_m: float
    depth_fn: Callable[[], np.ndarray] = field(repr=False, compare=False)

    @cached_property
    def depth_m(self) -> np.ndarray:
        """(360, 640) float32 z-depth along the optical axis of the surface seen at each
        (distorted) pixel [m]; ``inf`` where nothing is seen."""
        return self.depth_fn()


@dataclass(frozen=True)
class _Quad:
    corners_W: np.ndarray  # (4, 3)
    normal_W: np.ndarray  # (3,)
    u_hat_W: np.ndarray
    v_hat_W: np.ndarray
    texel_min_m: float  # the smaller level-0 texel side [m]
    pyramid: tuple[np.ndarray, ...]
    level_from_texture: tuple[np.ndarray, ...]  # per level: padded pixel (a, b, 1) → metres (s, t, 1) on u, v


class Renderer:
    """Renders a :class:`World` through the AR.Drone 2.0 front camera, with the laser dot."""

    def __init__(self, world: World, camera: CameraConfig, laser: LaserConfig, seed: int = 0) -> None:
        """Precompute the distortion maps, vignette, noise banks and texture pyramids.

        Args:
            world: the scene.
            camera: intrinsics, distortion and image size.
            laser: baseline and range of the laser pointer.
            seed: sensor-noise seed (with the frame index, it fixes each frame's noise).
        """
        self.world = world
        self.camera = camera
        self.laser = laser
        self.seed = int(seed)
        w, h = camera.width_px, camera.height_px
        grid_u, grid_v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        xy_n = undistort_normalized(np.column_stack([grid_u.ravel(), grid_v.ravel()]), camera)
        canvas_u = camera.fx_px * xy_n[:, 0] + camera.cx_px
        canvas_v = camera.fy_px * xy_n[:, 1] + camera.cy_px
        # canvas pixel (i, j) is the pinhole pixel (i - ox, j - oy)
        self._ox = 2 - math.floor(canvas_u.min())
        self._oy = 2 - math.floor(canvas_v.min())
        self._canvas_w = math.ceil(canvas_u.max()) + self._ox + 3
        self._canvas_h = math.ceil(canvas_v.max()) + self._oy + 3
        map_x = (canvas_u + self._ox).reshape(h, w).astype(np.float32)
        map_y = (canvas_v + self._oy).reshape(h, w).astype(np.float32)
        self._map1, self._map2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)  # fastest for uint8
        self._map_x, self._map_y = map_x, map_y  # fastest for float32, and exact
        self._K_canvas = np.array(
            [[camera.fx_px, 0.0, camera.cx_px + self._ox], [0.0, camera.fy_px, camera.cy_px + self._oy], [0, 0, 1.0]]
        )
        # vignetting: gain 1 at the centre falling quadratically in radius to the corner gain
        r2 = ((grid_u - camera.cx_px) ** 2 + (grid_v - camera.cy_px) ** 2) / (camera.cx_px**2 + camera.cy_px**2)
        gain = 1.0 - (1.0 - VIGNETTE_CORNER_GAIN) * r2
        self._vignette = np.repeat(np.round(255.0 * gain).astype(np.uint8)[..., None], 3, axis=2)
        rng = np.random.default_rng([self.seed & 0xFFFFFFFF, 0x5E15])
        noise = rng.normal(0.0, NOISE_SIGMA_DN, size=(_NOISE_BANKS, h + _NOISE_PAD_PX, w + _NOISE_PAD_PX, 3))
        noise = np.round(noise)
        self._noise_pos = np.clip(noise, 0, 255).astype(np.uint8)
        self._noise_neg = np.clip(-noise, 0, 255).astype(np.uint8)
        self._quads = tuple(_make_quad(s) for s in world.surfaces)
        self._corners_W = np.array([q.corners_W for q in self._quads]).reshape(-1, 4, 3)
        self._normals_W = np.array([q.normal_W for q in self._quads]).reshape(-1, 3)
        self._u_hat_W = np.array([q.u_hat_W for q in self._quads]).reshape(-1, 3)
        self._v_hat_W = np.array([q.v_hat_W for q in self._quads]).reshape(-1, 3)
        # frustum side planes through the camera centre, as (a, b) with a·x + b·z ≥ 0 inside
        self._frustum = (
            (camera.fx_px, camera.cx_px + self._ox),  # canvas column ≥ 0
            (-camera.fx_px, self._canvas_w - 1 - camera.cx_px - self._ox),  # column ≤ w − 1
            (camera.fy_px, camera.cy_px + self._oy),
            (-camera.fy_px, self._canvas_h - 1 - camera.cy_px - self._oy),
        )
        self._cols = np.arange(self._canvas_w, dtype=np.float32)
        self._rows = np.arange(self._canvas_h, dtype=np.float32)

    def render(self, p_B_in_W_m: np.ndarray, q_WB: np.ndarray, frame_index: int) -> Render:
        """Render the camera's view from a body pose.

        Args:
            p_B_in_W_m: (3,) body position in W [m]; the camera centre is ``p_B + R_WB p_C_in_B_m``
                (the camera config's mount).
            q_WB: (4,) wxyz body-to-world rotation; the camera axes are ``R_WB @ R_BC``.
            frame_index: selects the sensor noise; the same seed and index give the same image.

        Returns:
            The image, per-pixel depth truth and the laser dot.
        """
        R_BC, p_C_in_B_m = camera_mount(self.camera)
        R_WB = quat_to_rotation(np.asarray(q_WB, dtype=float))
        p_C_in_W_m = np.asarray(p_B_in_W_m, dtype=float) + R_WB @ p_C_in_B_m
        R_WC = R_WB @ R_BC
        canvas, inv_z = self._rasterize(p_C_in_W_m, R_WC.T)
        image = cv2.remap(canvas, self._map1, self._map2, cv2.INTER_LINEAR)
        image = cv2.multiply(image, self._vignette, scale=1.0 / 255.0)
        laser_pixel, laser_range_m = self._laser(image, p_C_in_W_m, R_WC)
        rng = np.random.default_rng([self.seed & 0xFFFFFFFF, int(frame_index) & 0xFFFFFFFF])
        bank, dy, dx = (int(k) for k in rng.integers(0, [_NOISE_BANKS, _NOISE_PAD_PX, _NOISE_PAD_PX]))
        h, w = image.shape[:2]
        cv2.add(image, self._noise_pos[bank, dy : dy + h, dx : dx + w], dst=image)
        cv2.subtract(image, self._noise_neg[bank, dy : dy + h, dx : dx + w], dst=image)
        return Render(image, laser_pixel, laser_range_m, lambda: self._depth(inv_z))

    def _depth(self, inv_z: np.ndarray) -> np.ndarray:
        """The distorted image's depth [m] from the canvas's inverse depth (:class:`Render`)."""
        inv_z_img = cv2.remap(inv_z, self._map_x, self._map_y, cv2.INTER_LINEAR)
        depth = np.full(inv_z_img.shape, np.inf, np.float32)
        np.divide(1.0, inv_z_img, out=depth, where=inv_z_img > 1e-6)
        return depth

    def _rasterize(self, p_C_in_W_m: np.ndarray, R_CW: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Draw every visible rectangle into the undistorted canvas with a z-buffer.

        Returns:
            (canvas_h, canvas_w, 3) uint8 colours and (canvas_h, canvas_w) float32 inverse depth
            [1/m] (0 where nothing was drawn).
        """
        canvas = np.zeros((self._canvas_h, self._canvas_w, 3), np.uint8)
        inv_z = np.zeros((self._canvas_h, self._canvas_w), np.float32)
        K = self._K_canvas
        corners_C = (self._corners_W - p_C_in_W_m) @ R_CW.T  # (M, 4, 3)
        x, y, z = corners_C[..., 0], corners_C[..., 1], corners_C[..., 2]
        culled = np.all(z < NEAR_M, axis=1)
        for k, (a, b) in enumerate(self._frustum):
            culled |= np.all(a * (x if k < 2 else y) + b * z < 0, axis=1)
        normals_C = self._normals_W @ R_CW.T
        d_C = np.einsum("mk,mk->m", normals_C, corners_C[:, 0])
        culled |= np.abs(d_C) < 1e-6  # seen edge-on
        # 1/z = n·K⁻¹[i, j, 1] / d for canvas pixel (i, j): coefficients of i, j and 1
        with np.errstate(divide="ignore", invalid="ignore"):
            coef = np.column_stack([
                normals_C[:, 0] / K[0, 0], normals_C[:, 1] / K[1, 1],
                normals_C[:, 2] - normals_C[:, 0] * K[0, 2] / K[0, 0] - normals_C[:, 1] * K[1, 2] / K[1, 1],
            ]) / d_C[:, None]
        # texture (level 0, metres) → canvas homography for every rectangle: K [û_C v̂_C p0_C]
        plane = np.stack([self._u_hat_W @ R_CW.T, self._v_hat_W @ R_CW.T, corners_C[:, 0]], axis=2)
        P = K @ plane  # (M, 3, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv_all = corners_C[..., :2] / z[..., None] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
        z_near = np.min(np.where(z > 0, z, np.inf), axis=1)
        candidates = np.flatnonzero(~culled)
        # front to back, so that hidden rectangles fail the depth test before they are warped
        for m in candidates[np.argsort(z_near[candidates], kind="stable")]:
            if np.all(z[m] >= NEAR_M):
                uv = uv_all[m]
                z_min = float(z_near[m])
            else:
                polygon = _clip_near(corners_C[m])
                uv = polygon[:, :2] / polygon[:, 2:3] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
                z_min = NEAR_M
            x0 = max(0, int(uv[:, 0].min()))
            y0 = max(0, int(uv[:, 1].min()))
            x1 = min(self._canvas_w, int(uv[:, 0].max()) + 2)
            y1 = min(self._canvas_h, int(uv[:, 1].max()) + 2)
            if x1 <= x0 or y1 <= y0:
                continue
            a_i, a_j, a_0 = (float(c) for c in coef[m])
            iz = np.add.outer(a_j * self._rows[y0:y1] + a_0, a_i * self._cols[x0:x1])  # float32
            visible = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.fillConvexPoly(visible, np.round((uv - (x0, y0)) * 16).astype(np.int32), 255, cv2.LINE_8, 4)
            z_roi = inv_z[y0:y1, x0:x1]
            cv2.bitwise_and(visible, cv2.compare(iz, z_roi, cv2.CMP_GT), dst=visible)
            bx, by, bw, bh = cv2.boundingRect(visible)  # warp only what survived the depth test
            if bw == 0:
                continue
            visible, iz = visible[by : by + bh, bx : bx + bw], iz[by : by + bh, bx : bx + bw]
            x0, y0, x1, y1 = x0 + bx, y0 + by, x0 + bx + bw, y0 + by + bh
            z_roi = inv_z[y0:y1, x0:x1]
            quad = self._quads[m]
            texels_per_px = z_min / (K[0, 0] * quad.texel_min_m)
            level = min(len(quad.pyramid) - 1, max(0, int(np.log2(max(texels_per_px, 1.0)))))
            H = P[m] @ quad.level_from_texture[level]
            H[0] -= x0 * H[2]
            H[1] -= y0 * H[2]
            warped = cv2.warpPerspective(
                quad.pyramid[level], H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
            cv2.copyTo(iz, visible, z_roi)
            cv2.copyTo(warped, visible, canvas[y0:y1, x0:x1])
        return canvas, inv_z

    def _laser(self, image: np.ndarray, p_C_in_W_m: np.ndarray, R_WC: np.ndarray) -> tuple[tuple[float, float] | None, float]:
        """Cast the laser ray, blend its dot into ``image`` in place; return its pixel and range."""
        h = self.laser.baseline_m
        origin_W = p_C_in_W_m + R_WC @ np.array([0.0, h, 0.0])
        range_m = float(self.world.ray_cast(origin_W[None], R_WC[:, 2][None])[0])
        if not range_m <= self.laser.max_range_m:
            return None, float("nan")
        p_hit_C = np.array([0.0, h, range_m])
        # hidden from the camera by something nearer on the camera's line of sight?
        seen_m = float(self.world.ray_cast(p_C_in_W_m[None], (R_WC @ p_hit_C)[None])[0])
        if seen_m < np.linalg.norm(p_hit_C) - 1e-3:
            return None, range_m
        u, v = project(p_hit_C[None], self.camera)[0]
        rows, cols = image.shape[:2]
        if not (0 <= u <= cols - 1 and 0 <= v <= rows - 1):
            return None, range_m
        r = int(math.ceil(4 * LASER_SIGMA_PX))
        x0, x1 = max(0, int(u) - r), min(cols, int(u) + r + 2)
        y0, y1 = max(0, int(v) - r), min(rows, int(v) + r + 2)
        gx = np.arange(x0, x1) - u
        gy = np.arange(y0, y1) - v
        alpha = LASER_PEAK_ALPHA * np.exp(-(gy[:, None] ** 2 + gx[None, :] ** 2) / (2 * LASER_SIGMA_PX**2))
        patch = image[y0:y1, x0:x1].astype(np.float64)
        patch += alpha[..., None] * (LASER_BGR - patch)
        image[y0:y1, x0:x1] = np.round(patch).astype(np.uint8)
        return (float(u), float(v)), range_m


def _make_quad(surface) -> _Quad:
    """Texture pyramid (each level padded by replication) and the texel → metre maps."""
    levels = [surface.texture]
    while len(levels) <= _MAX_MIP_LEVEL and min(levels[-1].shape[:2]) >= 8:
        levels.append(cv2.pyrDown(levels[-1]))
    # the padding lets the warp use the constant border (much faster than replicate) while pixels
    # on the rectangle's edge still sample texture, not black
    pad = _TEXTURE_PAD_PX
    pyramid = tuple(cv2.copyMakeBorder(level, pad, pad, pad, pad, cv2.BORDER_REPLICATE) for level in levels)
    u_len, v_len = np.linalg.norm(surface.u_W), np.linalg.norm(surface.v_W)
    texel_u, texel_v = u_len / surface.texture.shape[1], v_len / surface.texture.shape[0]
    # a level-L pixel centre a sits at level-0 pixel 2^L (a + ½) − ½, i.e. at 2^L (a + ½) texels;
    # in the padded image it is pixel a + pad
    maps = []
    for level in range(len(pyramid)):
        k = 2.0**level
        maps.append(
            np.array([[k * texel_u, 0, k * texel_u * (0.5 - pad)], [0, k * texel_v, k * texel_v * (0.5 - pad)], [0, 0, 1.0]])
        )
    return _Quad(
        corners_W=surface.corners_W,
        normal_W=surface.normal_W,
        u_hat_W=surface.u_W / u_len,
        v_hat_W=surface.v_W / v_len,
        texel_min_m=min(texel_u, texel_v),
        pyramid=pyramid,
        level_from_texture=tuple(maps),
    )


def _clip_near(polygon_C: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex polygon (K, 3) in C against ``z ≥ NEAR_M``."""
    inside = polygon_C[:, 2] >= NEAR_M
    if inside.all():
        return polygon_C
    out = []
    count = len(polygon_C)
    for i in range(count):
        p, q = polygon_C[i], polygon_C[(i + 1) % count]
        if inside[i]:
            out.append(p)
        if inside[i] != inside[(i + 1) % count]:
            t = (NEAR_M - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.array(out).reshape(-1, 3)
