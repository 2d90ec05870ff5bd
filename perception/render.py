"""Synthetic marker images with ground truth: planar textures (marker boards, ChArUco boards) warped into a camera
image at a known ``T_cam_obj`` (exact homography of the pinhole model, then the lens distortion by remapping),
with blur, sensor noise, lighting change and partial occlusion.

Texture pixel ``(i, j)`` (column, row) covers the plane point ``x = (i + 0.5) s - W/2``, ``y = H/2 - (j + 0.5) s``
(``s`` metres per texel; plane frame x right, y up, z out of the printed face), so the ground truth is exact to
the texel. Textures are mip-mapped (``cv2.pyrDown``) so that distant boards are not aliased.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from geometry import Transform
from geometry.fileio import atomic_write_text

from .camera import CameraModel
from .errors import PerceptionError
from .markers import get_dictionary
from .objects import BoardSpec, ObjectModel

__all__ = [
    "PlanarTexture",
    "Degradation",
    "object_texture",
    "board_texture",
    "clutter_background",
    "render",
    "degrade",
    "marker_visibility",
    "render_sequence",
    "write_sequence",
]


@dataclass(frozen=True, eq=False)
class PlanarTexture:
    """A texture on the plane z = 0 of frame ``plane``: ``levels[0]`` (H, W) uint8 at ``m_per_px`` metres per texel,
    centred on the plane origin; ``levels[k]`` is downsampled by 2^k."""

    levels: tuple[np.ndarray, ...]
    m_per_px: float

    @property
    def size_m(self) -> tuple[float, float]:
        h, w = self.levels[0].shape
        return w * self.m_per_px, h * self.m_per_px


def _mipmap(img: np.ndarray, n: int = 5) -> tuple[np.ndarray, ...]:
    import cv2

    lv = [img]
    for _ in range(n):
        if min(lv[-1].shape) < 32:
            break
        lv.append(cv2.pyrDown(lv[-1]))
    return tuple(lv)


def object_texture(
    obj: ObjectModel,
    *,
    side_m: float | None = None,
    px_per_m: float = 4000.0,
    border_bits: int = 1,
    size_m: tuple[float, float] | None = None,
) -> PlanarTexture:
    """A white board carrying the object's markers, for objects whose markers all lie on z = 0 facing +z.

    side_m : board side (square, centred on the origin); default: the marker extent plus a 2 cm rim.
    size_m : (width along x, height along y) of a rectangular board instead (m), centred on the origin.
    """
    import cv2

    dic = get_dictionary(obj.dictionary)
    for m in obj.markers:
        if abs(m.T_obj_marker.translation[2]) > 1e-9 or np.abs(m.T_obj_marker.rotation[:, 2] - [0, 0, 1]).max() > 1e-9:
            raise PerceptionError(f"object_texture needs planar markers on z = 0 facing +z (marker {m.id} is not)")
    if size_m is None:
        if side_m is None:
            side_m = 2 * (np.abs(obj.all_corners_obj()[:, :2]).max() + 0.02)
        size_m = (side_m, side_m)
    w_m, h_m = (float(v) for v in size_m)
    if not (w_m > 0 and h_m > 0):
        raise PerceptionError(f"texture size must be positive, got {size_m}")
    nx = int(np.ceil(w_m * px_per_m / 16.0)) * 16  # divisible by 16 for exact mip levels
    s = w_m / nx
    ny = int(round(h_m / s / 16.0)) * 16
    if ny < 16 or abs(ny * s - h_m) > 16 * s:
        raise PerceptionError(f"cannot texture a {w_m} x {h_m} m board at {px_per_m} px/m")
    h_m = ny * s
    tex = np.full((ny, nx), 255, np.uint8)
    for m in obj.markers:
        k = int(round(m.size_m / s))
        im = cv2.aruco.generateImageMarker(dic, int(m.id), k, borderBits=border_bits)
        c = m.corners_obj()  # TL, TR, BR, BL in plane coordinates
        src = np.array([[0, 0], [k, 0], [k, k], [0, k]], np.float32) - 0.5
        dst = np.stack([(c[:, 0] + w_m / 2) / s - 0.5, (h_m / 2 - c[:, 1]) / s - 0.5], axis=1).astype(np.float32)
        Hm = cv2.getPerspectiveTransform(src, dst)
        warped = cv2.warpPerspective(im, Hm, (nx, ny), flags=cv2.INTER_NEAREST, borderValue=255)
        mask = cv2.warpPerspective(np.full_like(im, 255), Hm, (nx, ny), flags=cv2.INTER_NEAREST, borderValue=0)
        tex = np.where(mask > 0, warped, tex)
    return PlanarTexture(_mipmap(tex), s)


def board_texture(board: BoardSpec, *, px_per_m: float = 8000.0, margin_m: float = 0.01) -> PlanarTexture:
    """A ChArUco / grid board texture with a white margin; plane frame = the board's object frame (centre, y up)."""
    w, h = board.size_m()
    s = 1.0 / px_per_m
    W = int(np.ceil((w + 2 * margin_m) / s / 16.0)) * 16
    H = int(np.ceil((h + 2 * margin_m) / s / 16.0)) * 16
    bw, bh = int(round(w / s)), int(round(h / s))
    img = board.cv_board().generateImage((bw, bh), marginSize=0, borderBits=1)
    tex = np.full((H, W), 255, np.uint8)
    y0, x0 = (H - bh) // 2, (W - bw) // 2
    tex[y0 : y0 + bh, x0 : x0 + bw] = img
    # generateImage centres the board in its image; shift so the board centre is the plane origin
    if (H - bh) % 2 or (W - bw) % 2:
        raise PerceptionError("board texture size must keep the board centred; change px_per_m")
    return PlanarTexture(_mipmap(tex), s)


def clutter_background(rng: np.random.Generator, w: int = 640, h: int = 480) -> np.ndarray:
    """A (h, w) uint8 background of low-frequency clutter: smooth noise plus a few rectangles (a lab wall,
    furniture)."""
    import cv2

    small = rng.uniform(40, 200, (6, 8)).astype(np.float32)
    bg = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(4):
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        cv2.rectangle(
            bg,
            (int(x0), int(y0)),
            (int(x0 + rng.integers(20, 200)), int(y0 + rng.integers(20, 200))),
            float(rng.uniform(30, 220)),
            -1,
        )
    return np.clip(bg, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Degradation:
    """Image degradations of a real indoor camera. Pixel values are 0..255.

    blur_sigma_px : Gaussian blur (defocus). motion_blur_px : length of a linear motion blur (0: none).
    noise_std : Gaussian sensor noise. gain, offset : lighting ``I' = gain I + offset``. gradient : relative
    brightness change across the image (a side light). occlusion : list of (x0, y0, x1, y1) rectangles painted
    with ``occluder_value``.
    """

    blur_sigma_px: float = 0.0
    motion_blur_px: float = 0.0
    motion_angle_rad: float = 0.0
    noise_std: float = 0.0
    gain: float = 1.0
    offset: float = 0.0
    gradient: float = 0.0
    gradient_angle_rad: float = 0.0
    occlusion: tuple[tuple[int, int, int, int], ...] = ()
    occluder_value: int = 60

    @staticmethod
    def random_indoor(
        rng: np.random.Generator,
        *,
        occlusion_prob: float = 0.2,
        width: int = 640,
        height: int = 480,
        target_box: Sequence[float] | None = None,
    ) -> Degradation:
        """Draws of blur, noise, lighting (and sometimes an occluder over part of ``target_box``)."""
        occ: list[tuple[int, int, int, int]] = []
        if target_box is not None and rng.random() < occlusion_prob:
            x0, y0, x1, y1 = target_box
            w, h = x1 - x0, y1 - y0
            # a hand or a rung: a bar over up to a third of the object
            if rng.random() < 0.5:
                cx = rng.uniform(x0, x1)
                bw = rng.uniform(0.08, 0.3) * w
                occ.append((int(cx - bw / 2), int(y0 - 10), int(cx + bw / 2), int(y1 + 10)))
            else:
                cy = rng.uniform(y0, y1)
                bh = rng.uniform(0.08, 0.3) * h
                occ.append((int(x0 - 10), int(cy - bh / 2), int(x1 + 10), int(cy + bh / 2)))
        return Degradation(
            blur_sigma_px=float(rng.uniform(0.3, 1.0)),
            noise_std=float(rng.uniform(1.0, 4.0)),
            gain=float(rng.uniform(0.6, 1.2)),
            offset=float(rng.uniform(-20, 20)),
            gradient=float(rng.uniform(0.0, 0.4)),
            gradient_angle_rad=float(rng.uniform(0, 2 * np.pi)),
            occlusion=tuple(occ),
            occluder_value=int(rng.integers(20, 200)),
        )


def _homography(tex: PlanarTexture, level: int, T_cam_plane: Transform, K: np.ndarray) -> np.ndarray:
    s0 = tex.m_per_px
    H0, W0 = tex.levels[0].shape
    W, H = W0 * s0, H0 * s0
    # cv2.pyrDown keeps even samples: texel i of level L sits on texel 2^L i of level 0, whose centre is at
    # x = (2^L i + 0.5) s0 - W/2 (not at the centre of the 2^L x 2^L block it summarises)
    sL = s0 * 2**level
    A = np.array([[sL, 0.0, 0.5 * s0 - W / 2], [0.0, -sL, H / 2 - 0.5 * s0], [0.0, 0.0, 1.0]])
    R, t = T_cam_plane.rotation, T_cam_plane.translation
    return K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A


def _distortion_maps(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """For each distorted output pixel, the ideal (undistorted) pixel it samples: (height, width) float32 x and y
    maps for ``cv2.remap`` (read-only; cached per camera matrix, distortion and image size)."""
    return _distortion_maps_for(tuple(camera.K.ravel()), tuple(camera.dist), camera.width, camera.height)


@lru_cache(maxsize=4)
def _distortion_maps_for(K: tuple[float, ...], dist: tuple[float, ...], width: int, height: int):
    import cv2

    K_, dist_ = np.array(K).reshape(3, 3), np.array(dist)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K_, dist_, P=K_).reshape(height, width, 2)
    maps = (und[..., 0].astype(np.float32), und[..., 1].astype(np.float32))
    for m in maps:
        m.flags.writeable = False
    return maps


def render(
    tex: PlanarTexture,
    T_cam_plane: Transform,
    camera: CameraModel,
    *,
    background: np.ndarray | int = 128,
) -> np.ndarray:
    """The (height, width) uint8 image of the textured plane at ``T_cam_plane`` (no degradation)."""
    import cv2

    W, H = camera.width, camera.height
    z = T_cam_plane.translation[2]
    if z <= 0:
        raise PerceptionError(f"the plane origin is behind the camera (z = {z:.3f} m)")
    # mip level: texels no smaller than ~1 output pixel at the nearest part of the plane
    corners = np.array([[sx, sy, 0.0] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5)]) * np.array([*tex.size_m, 0])
    zmin = max(T_cam_plane.apply(corners)[:, 2].min(), 1e-3)
    px_per_texel = camera.fx * tex.m_per_px / zmin
    level = int(np.clip(np.floor(np.log2(max(1.0 / px_per_texel, 1.0))), 0, len(tex.levels) - 1))
    Hm = _homography(tex, level, T_cam_plane, camera.K)
    src = tex.levels[level]
    warped = cv2.warpPerspective(src, Hm, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    mask = cv2.warpPerspective(np.full_like(src, 255), Hm, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
    bg = np.full((H, W), background, np.uint8) if np.isscalar(background) else np.asarray(background, np.uint8)
    a = mask.astype(np.float32) / 255.0
    out = (a * warped + (1.0 - a) * bg).astype(np.float32)
    if camera.has_distortion:
        mx, my = _distortion_maps(camera)
        out = cv2.remap(out, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def degrade(image: np.ndarray, d: Degradation, rng: np.random.Generator) -> np.ndarray:
    """Apply occlusion, lighting, blur and noise (in that order) to a uint8 image."""
    import cv2

    img = image.astype(np.float32)
    for x0, y0, x1, y1 in d.occlusion:
        img[max(0, y0) : max(0, y1), max(0, x0) : max(0, x1)] = d.occluder_value
    H, W = img.shape
    if d.gradient:
        u = np.linspace(-1, 1, W, dtype=np.float32)[None, :]
        v = np.linspace(-1, 1, H, dtype=np.float32)[:, None]
        g = (1.0 + 0.5 * d.gradient * (np.cos(d.gradient_angle_rad) * u + np.sin(d.gradient_angle_rad) * v)) * d.gain
        img *= g.astype(np.float32)
    else:
        img *= d.gain
    img += d.offset
    if d.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), d.blur_sigma_px)
    if d.motion_blur_px >= 1.0:
        n = int(np.ceil(d.motion_blur_px)) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        dx, dy = np.cos(d.motion_angle_rad), np.sin(d.motion_angle_rad)
        for s in np.linspace(-d.motion_blur_px / 2, d.motion_blur_px / 2, 4 * n):
            k[int(round(c + s * dy)), int(round(c + s * dx))] = 1.0
        img = cv2.filter2D(img, -1, k / k.sum())
    if d.noise_std > 0:
        img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(d.noise_std)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def marker_visibility(
    obj: ObjectModel, T_cam_obj: Transform, camera: CameraModel, occlusion: Sequence[tuple[int, int, int, int]] = ()
) -> list[dict]:
    """Per marker: ``id``, ``side_px`` (mean projected side), ``view_angle_deg`` (between the marker normal and
    the line of sight), ``in_image`` (all corners at least 2 px inside), ``occluded`` (fraction of its corners
    covered by an occluder)."""
    out = []
    for m in obj.markers:
        T = T_cam_obj @ m.T_obj_marker
        c = T_cam_obj.apply(m.corners_obj())
        if np.any(c[:, 2] <= 0):
            out.append({"id": m.id, "side_px": 0.0, "view_angle_deg": 90.0, "in_image": False, "occluded": 1.0})
            continue
        uv = camera.project(c)
        side = float(np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1).mean())
        n = T.rotation[:, 2]
        los = -T.translation / np.linalg.norm(T.translation)
        ang = float(np.degrees(np.arccos(np.clip(n @ los, -1, 1))))
        inside = bool(np.all((uv >= 2) & (uv <= np.array([camera.width - 3, camera.height - 3]))))
        # occluded fraction: sample the marker quad on a 5x5 grid
        g = np.linspace(-0.5, 0.5, 5) * m.size_m
        pts = np.array([[x, y, 0.0] for x in g for y in g])
        puv = camera.project(T.apply(pts))
        cov = np.zeros(len(puv), bool)
        for x0, y0, x1, y1 in occlusion:
            cov |= (puv[:, 0] >= x0) & (puv[:, 0] < x1) & (puv[:, 1] >= y0) & (puv[:, 1] < y1)
        out.append(
            {"id": m.id, "side_px": side, "view_angle_deg": ang, "in_image": inside, "occluded": float(cov.mean())}
        )
    return out


def render_sequence(
    tex: PlanarTexture,
    poses: Sequence[Transform],
    camera: CameraModel,
    rng: np.random.Generator,
    *,
    degradation: Degradation | None = None,
    background: np.ndarray | int = 128,
    fps: float = 30.0,
    motion_blur: bool = True,
) -> list[np.ndarray]:
    """Rendered, degraded frames (height, width) uint8 of a plane moving through ``poses`` (``T_cam_plane``, one
    per frame at ``fps``). Motion blur follows the image-space speed of the plane origin over a third of a frame."""
    d0 = degradation or Degradation()
    out = []
    prev = None
    for T in poses:
        mb, ang = 0.0, 0.0
        if motion_blur and prev is not None:
            duv = camera.project(T.translation[None])[0] - camera.project(prev.translation[None])[0]
            mb, ang = float(np.linalg.norm(duv) / 3.0), float(np.arctan2(duv[1], duv[0]))
        prev = T
        d = Degradation(**{**d0.__dict__, "motion_blur_px": mb, "motion_angle_rad": ang})
        out.append(degrade(render(tex, T, camera, background=background), d, rng))
    return out


def write_sequence(folder, frames: Sequence[np.ndarray], poses: Sequence[Transform], *, fps: float = 30.0) -> None:
    """Write ``frame_NNNNNN.png`` images and ``ground_truth.csv`` (``frame,t,x,y,z,qx,qy,qz,qw``: ``T_cam_obj``)."""
    from pathlib import Path

    import cv2

    if len(frames) != len(poses):
        raise PerceptionError(f"{len(frames)} frames but {len(poses)} poses")
    f = Path(folder)
    f.mkdir(parents=True, exist_ok=True)
    lines = ["frame,t,x,y,z,qx,qy,qz,qw"]
    for i, (img, T) in enumerate(zip(frames, poses)):
        cv2.imwrite(str(f / f"frame_{i:06d}.png"), img)
        q = T.quat_xyzw
        lines.append(",".join([str(i), f"{i / fps:.9g}"] + [f"{v:.9g}" for v in (*T.translation, *q)]))
    atomic_write_text(f / "ground_truth.csv", "\n".join(lines) + "\n")
