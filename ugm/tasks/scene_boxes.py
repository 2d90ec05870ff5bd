"""Obstacle boxes placed from their own ArUco markers: a box file per box (a marker layout and its size), the
camera image of the boxes, and their poses in the robot base from that image.

Box file (YAML)::

    name: crate
    size_m: [0.30, 0.20, 0.25]          # full side lengths along the box's x, y, z (m)
    dictionary: DICT_6X6_250
    markers:                            # perception's object-file markers, on the top face
      - {id: 20, size_m: 0.06, T_obj_marker: {translation_m: [-0.07, 0, 0], quaternion_xyzw: [0, 0, 0, 1]}}
      - {id: 21, size_m: 0.06, T_obj_marker: {translation_m: [0.07, 0, 0], quaternion_xyzw: [0, 0, 0, 1]}}

The markers are an object of :mod:`perception.objects` whose frame ``obj`` is the centre of the box's top face, x
and y along the box's sides, z up out of the face; every marker lies on that face (z = 0, facing +z) and within
it. The box's centre is ``T_obj_box = Trans(0, 0, -size_z / 2)``.

:func:`place_boxes` detects the markers in one image (:class:`perception.markers.MarkerDetector`), fuses each
box's visible markers into one pose (:class:`perception.objects.ObjectPoseEstimator`) and moves it into the base
by ``T_base_cam``. A box none of whose markers is seen is refused (:class:`BoxNotSeen`): nothing is planned
around a box that is not where the camera says. Frames: ``base``, ``cam`` (OpenCV optical), ``obj`` (the top face),
``box`` (its centre). Metres and radians.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from geometry import Transform
from geometry.so3 import hat
from perception.camera import CameraModel
from perception.errors import PerceptionError
from perception.markers import MarkerDetector
from perception.objects import MarkerSpec, ObjectModel, ObjectPoseEstimator, object_from_dict, read_yaml_mapping
from perception.render import PlanarTexture, object_texture, render
from planning.collision import Box

from .errors import TaskInputError

__all__ = [
    "BoxFileError",
    "BoxNotSeen",
    "BoxObject",
    "PlacedBox",
    "box_object",
    "box_from_dict",
    "load_box_file",
    "render_boxes",
    "place_boxes",
    "planner_boxes",
    "check_distinct",
]


class BoxFileError(TaskInputError):
    """A box file cannot be used (the message names the file and the key)."""


class BoxNotSeen(TaskInputError):
    """None of a box's markers is seen: the box cannot be placed, so nothing is planned around it."""


@dataclass(frozen=True, eq=False)
class BoxObject:
    """An obstacle box that carries markers: ``size_m`` (3,) full side lengths (m), ``markers`` (the object of
    its top face), ``source`` (the file it came from, or ``""``)."""

    name: str
    size_m: np.ndarray
    markers: ObjectModel
    source: str = ""

    @property
    def T_obj_box(self) -> Transform:
        """The box centre in the top face's frame."""
        return Transform.from_translation([0.0, 0.0, -0.5 * float(self.size_m[2])])

    @cached_property
    def texture(self) -> PlanarTexture:
        """The printed top face (white, its markers), for the simulated camera."""
        return object_texture(self.markers, size_m=(float(self.size_m[0]), float(self.size_m[1])), px_per_m=2000.0)


@dataclass(frozen=True, eq=False)
class PlacedBox:
    """A box where its markers put it: ``T_base_box`` (its centre), the markers used, the fused pose's RMS (px),
    and ``std_m``, the largest standard deviation of its centre (m) from the fused pose's covariance."""

    box: BoxObject
    T_base_box: Transform
    marker_ids: tuple[int, ...]
    rms_px: float
    std_m: float = 0.0

    def to_dict(self) -> dict:
        d = self.T_base_box.to_dict("base", self.box.name)
        return {
            "name": self.box.name,
            "size_m": self.box.size_m.tolist(),
            "translation_m": d["translation_m"],
            "quaternion_xyzw": d["quaternion_xyzw"],
            "marker_ids": list(self.marker_ids),
            "rms_px": self.rms_px,
            "std_m": self.std_m,
        }


def _check_face(markers: ObjectModel, size: np.ndarray, where: str) -> None:
    for m in markers.markers:
        T = m.T_obj_marker
        if abs(T.translation[2]) > 1e-6 or np.abs(T.rotation[:, 2] - [0.0, 0.0, 1.0]).max() > 1e-6:
            raise BoxFileError(f"{where}: marker {m.id} is not on the top face (z = 0, facing +z)")
        c = np.abs(m.corners_obj()[:, :2])
        if np.any(c > size[:2] / 2 + 1e-9):
            raise BoxFileError(
                f"{where}: marker {m.id} (size {m.size_m} m at {np.round(T.translation[:2], 3).tolist()}) does not fit "
                f"on the {size[0]:g} x {size[1]:g} m top face"
            )


def box_from_dict(d: Mapping[str, Any], *, where: str = "box") -> BoxObject:
    """A box from its mapping (see the module docstring); errors name ``where`` and the key."""
    if not isinstance(d, Mapping):
        raise BoxFileError(f"{where}: a box must be a mapping")
    extra = set(d) - {"name", "size_m", "dictionary", "markers"}
    if extra:
        raise BoxFileError(f"{where}: unknown keys {sorted(extra)}; allowed dictionary, markers, name, size_m")
    size = d.get("size_m")
    ok = isinstance(size, list) and len(size) == 3 and all(isinstance(v, (int, float)) for v in size)
    if not ok or isinstance(size, bool) or not all(np.isfinite(v) and v > 0 for v in size):
        raise BoxFileError(f"{where}: 'size_m' must be 3 positive lengths in metres, got {size!r}")
    name = str(d.get("name", Path(where).stem))
    try:
        markers = object_from_dict({k: d[k] for k in ("dictionary", "markers") if k in d} | {"name": name}, where=where)
    except PerceptionError as e:
        raise BoxFileError(str(e)) from None
    size_a = np.asarray(size, dtype=np.float64)
    _check_face(markers, size_a, where)
    return BoxObject(name, size_a, markers, where)


def load_box_file(path: str | Path) -> BoxObject:
    """Read a box file (YAML); errors name the file and the key."""
    try:
        data = read_yaml_mapping(path, "box")
    except PerceptionError as e:
        raise BoxFileError(str(e)) from None
    return box_from_dict(data, where=str(path))


def box_object(
    name: str,
    size_m: Sequence[float],
    marker_ids: Sequence[int],
    *,
    marker_size_m: float = 0.08,
    dictionary: str = "DICT_6X6_250",
) -> BoxObject:
    """A box with its markers on the top face: one at the centre, two along the longer side, or four in a 2 x 2
    grid (the face's quarters' centres)."""
    size = np.asarray(size_m, dtype=np.float64)
    sx, sy = float(size[0]), float(size[1])
    n = len(marker_ids)
    if n == 1:
        xy = [(0.0, 0.0)]
    elif n == 2:
        xy = [(-sx / 4, 0.0), (sx / 4, 0.0)] if sx >= sy else [(0.0, -sy / 4), (0.0, sy / 4)]
    elif n == 4:
        xy = [(x, y) for y in (sy / 4, -sy / 4) for x in (-sx / 4, sx / 4)]
    else:
        raise BoxFileError(f"box '{name}': give 1, 2 or 4 marker ids, got {len(marker_ids)}")
    cell = (sx / (2 if n == 4 or (n == 2 and sx >= sy) else 1), sy / (2 if n == 4 or (n == 2 and sy > sx) else 1))
    if min(cell) < 1.1 * marker_size_m:
        raise BoxFileError(f"box '{name}': {n} markers of {marker_size_m} m do not fit on a {sx:g} x {sy:g} m face")
    specs = tuple(
        MarkerSpec(int(mid), float(marker_size_m), Transform.from_translation([x, y, 0.0]))
        for mid, (x, y) in zip(marker_ids, xy)
    )
    return BoxObject(name, size, ObjectModel(name, dictionary, specs))


def render_boxes(
    boxes: Sequence[tuple[BoxObject, Transform]],
    camera: CameraModel,
    T_cam_base: Transform,
    background: np.ndarray | int = 128,
    *,
    hidden: Sequence[str] = (),
) -> np.ndarray:
    """The (H, W) uint8 image of the boxes' printed top faces at their true ``T_base_box``, the farthest first
    (a nearer face covers a farther one). Boxes named in ``hidden`` are not drawn (their markers covered)."""
    img = background
    faces = []
    for b, T_base_box in boxes:
        if b.name in hidden:
            continue
        T_cam_obj = T_cam_base @ T_base_box @ b.T_obj_box.inverse()
        if T_cam_obj.translation[2] > 0.05:
            faces.append((float(np.linalg.norm(T_cam_obj.translation)), b, T_cam_obj))
    for _, b, T in sorted(faces, key=lambda f: -f[0]):
        img = render(b.texture, T, camera, background=img)
    if np.isscalar(img):
        return np.full((camera.height, camera.width), img, np.uint8)
    return img


def place_boxes(
    image: np.ndarray,
    boxes: Sequence[BoxObject],
    camera: CameraModel,
    T_base_cam: Transform,
    *,
    corner_refinement: str = "subpix",
    pixel_noise_px: float = 0.3,
    max_std_m: float | None = None,
) -> list[PlacedBox]:
    """Each box where its markers put it in ``image`` (one detection pass, one fused PnP per box, moved into the
    base by ``T_base_cam``). Raises :class:`BoxNotSeen` naming the first box none of whose markers is seen, or
    whose centre is more uncertain than ``max_std_m``."""
    check_distinct(boxes)
    placed = []
    detectors: dict[str, MarkerDetector] = {}
    dets = {}
    for b in boxes:
        dic = b.markers.dictionary
        if dic not in dets:
            detectors[dic] = MarkerDetector(dic, corner_refinement=corner_refinement)
            dets[dic] = detectors[dic].detect(image)
        det = dets[dic]
        est = ObjectPoseEstimator(b.markers, camera, pixel_noise_px=pixel_noise_px).estimate(det, image)
        if est is None:
            seen = sorted({int(i) for i in np.asarray(det.ids).ravel()})
            src = f" ({b.source})" if b.source else ""
            raise BoxNotSeen(
                f"box '{b.name}'{src}: none of its markers {b.markers.ids} is seen in the camera image (seen: {seen}): "
                "it cannot be placed, so nothing is planned"
            )
        T_base_box = T_base_cam @ est.T_cam_obj @ b.T_obj_box
        std = _centre_std(est, b)
        ids = tuple(int(i) for i in est.marker_ids)
        if max_std_m is not None and std > max_std_m:
            raise BoxNotSeen(
                f"box '{b.name}': seen by markers {list(ids)} only, its centre is uncertain by {std * 100:.1f} cm "
                f"(more than {max_std_m * 100:.1f} cm): it cannot be placed well enough, so nothing is planned"
            )
        placed.append(PlacedBox(b, T_base_box, ids, float(est.rms_px), std))
    return placed


def _centre_std(est, b: BoxObject) -> float:
    """The largest standard deviation (m) of the box centre, from the fused pose's covariance of ``(dp, dtheta)``
    in the camera frame (the centre lies ``size_z / 2`` below the face: rotation error moves it too)."""
    if est.cov is None:
        return 0.0
    r = est.T_cam_obj.rotation @ b.T_obj_box.translation
    J = np.hstack([np.eye(3), -hat(r)])
    return float(np.sqrt(max(np.linalg.eigvalsh(J @ est.cov @ J.T).max(), 0.0)))


def check_distinct(boxes: Sequence[BoxObject]) -> None:
    """Refuse boxes that share a name, or a marker of one dictionary: each box needs markers of its own."""
    seen: dict[tuple[str, int], str] = {}
    names: set[str] = set()
    for b in boxes:
        if b.name in names:
            raise BoxFileError(f"two boxes are named '{b.name}': each box needs a name of its own")
        names.add(b.name)
        shared = sorted(i for i in b.markers.ids if (b.markers.dictionary, i) in seen)
        if shared:
            other = seen[(b.markers.dictionary, shared[0])]
            raise BoxFileError(
                f"boxes '{other}' and '{b.name}' share markers {shared}: each box needs markers of its own"
            )
        seen.update({(b.markers.dictionary, i): b.name for i in b.markers.ids})


def planner_boxes(placed: Sequence[PlacedBox], margin_m: float, *, sigmas: float = 3.0) -> list[Box]:
    """The planner's boxes: each placed box grown on every side by ``margin_m`` (servo lag, the fused pose's bias)
    plus ``sigmas`` standard deviations of its centre."""
    return [Box(p.T_base_box, p.box.size_m + 2.0 * (float(margin_m) + sigmas * p.std_m), p.box.name) for p in placed]
