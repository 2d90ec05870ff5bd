"""Objects carrying markers: the object file, marker layouts and boards, and the fused object pose.

Frame chain: ``T_base_obj = T_base_cam @ T_cam_marker @ T_marker_obj`` (robot base <- camera <- marker <- object),
with ``T_marker_obj = T_obj_marker^-1`` from the object file. Fusion does not chain single-marker poses: it solves
one weighted PnP over every visible corner of every known marker (see :class:`ObjectPoseEstimator`).

Object file (YAML)::

    name: board30
    dictionary: DICT_6X6_250
    markers:
      - {id: 0, size_m: 0.05, T_obj_marker: {translation_m: [-0.1, 0.1, 0], quaternion_xyzw: [0, 0, 0, 1]}}
      - ...

or a board (``board: {type: charuco | grid, ...}``, see :func:`board_from_dict`). Board objects use the board
centre as origin with x right, y up and z out of the printed face (OpenCV's board frame has y down and z into the
board; ``T_board_obj`` = rotation diag(1, -1, -1) about the centre).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from geometry import PoseFileError, Transform, pose_from_dict

from .camera import CameraModel
from .errors import NoMarkersError, ObjectFileError, PerceptionError, UnknownMarkerError
from .markers import (
    MarkerDetections,
    PoseCandidate,
    get_dictionary,
    marker_object_points,
    refine_pose,
    solve_marker_pose,
)

__all__ = [
    "MarkerSpec",
    "BoardSpec",
    "ObjectModel",
    "ObjectEstimate",
    "ObjectPoseEstimator",
    "load_object_file",
    "object_from_dict",
    "board_from_dict",
    "load_board_file",
    "square_board_object",
    "estimate_object_pose",
]


@dataclass(frozen=True, eq=False)
class MarkerSpec:
    """One marker on an object: ``id``, side ``size_m`` (metres, > 0), pose ``T_obj_marker``."""

    id: int
    size_m: float
    T_obj_marker: Transform

    def __post_init__(self) -> None:
        if not np.isfinite(self.size_m) or self.size_m <= 0:
            raise ObjectFileError(f"marker {self.id}: size_m must be > 0 metres, got {self.size_m}")

    def corners_obj(self) -> np.ndarray:
        """(4, 3) float64 marker corners in the object frame (OpenCV corner order)."""
        return self.T_obj_marker.apply(marker_object_points(self.size_m))


BoardType = Literal["charuco", "grid"]


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco or grid board. Lengths in metres. ``squares_x/y`` count squares (ChArUco) or markers (grid)."""

    type: BoardType
    squares_x: int
    squares_y: int
    marker_length_m: float
    dictionary: str = "DICT_6X6_250"
    square_length_m: float = 0.0  # charuco
    marker_separation_m: float = 0.0  # grid
    legacy_pattern: bool = False

    def cv_board(self):
        import cv2

        d = get_dictionary(self.dictionary)
        if self.type == "charuco":
            b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length_m, self.marker_length_m, d)
            b.setLegacyPattern(bool(self.legacy_pattern))
            return b
        return cv2.aruco.GridBoard((self.squares_x, self.squares_y), self.marker_length_m, self.marker_separation_m, d)

    def size_m(self) -> tuple[float, float]:
        if self.type == "charuco":
            return self.squares_x * self.square_length_m, self.squares_y * self.square_length_m
        sx = self.squares_x * self.marker_length_m + (self.squares_x - 1) * self.marker_separation_m
        sy = self.squares_y * self.marker_length_m + (self.squares_y - 1) * self.marker_separation_m
        return sx, sy

    def T_board_obj(self) -> Transform:
        """Object frame (board centre, y up, z out of the face) in OpenCV's board frame (corner, y down, z in)."""
        w, h = self.size_m()
        return Transform(np.diag([1.0, -1.0, -1.0]), [w / 2, h / 2, 0.0])


def board_from_dict(d: Mapping[str, Any], *, where: str = "board") -> BoardSpec:
    """``{type: charuco, squares_x, squares_y, square_length_m, marker_length_m, dictionary, legacy_pattern}`` or
    ``{type: grid, markers_x, markers_y, marker_length_m, marker_separation_m, dictionary}``."""
    if not isinstance(d, Mapping):
        raise ObjectFileError(f"{where}: a board must be a mapping, got {type(d).__name__}")
    t = d.get("type")
    allowed = {
        "charuco": {
            "type",
            "squares_x",
            "squares_y",
            "square_length_m",
            "marker_length_m",
            "dictionary",
            "legacy_pattern",
        },
        "grid": {"type", "markers_x", "markers_y", "marker_length_m", "marker_separation_m", "dictionary"},
    }
    if t not in allowed:
        raise ObjectFileError(f"{where}: 'type' must be 'charuco' or 'grid', got {t!r}")
    extra = set(d) - allowed[t]
    if extra:
        raise ObjectFileError(f"{where}: unknown keys {sorted(extra)} for a {t} board; allowed {sorted(allowed[t])}")

    def num(k: str, integer: bool = False) -> float:
        if k not in d:
            raise ObjectFileError(f"{where}: missing '{k}'")
        v = d[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
            raise ObjectFileError(f"{where}: '{k}' must be a positive number, got {v!r}")
        if integer and int(v) != v:
            raise ObjectFileError(f"{where}: '{k}' must be an integer, got {v!r}")
        return int(v) if integer else float(v)

    dic = str(d.get("dictionary", "DICT_6X6_250"))
    if t == "charuco":
        sq, ml = num("square_length_m"), num("marker_length_m")
        if ml >= sq:
            raise ObjectFileError(f"{where}: marker_length_m ({ml}) must be smaller than square_length_m ({sq})")
        b = BoardSpec(
            "charuco",
            num("squares_x", True),
            num("squares_y", True),
            ml,
            dic,
            square_length_m=sq,
            legacy_pattern=bool(d.get("legacy_pattern", False)),
        )
    else:
        sep = d.get("marker_separation_m")
        if isinstance(sep, bool) or not isinstance(sep, (int, float)) or sep < 0:
            raise ObjectFileError(f"{where}: 'marker_separation_m' must be a number >= 0, got {sep!r}")
        b = BoardSpec(
            "grid",
            num("markers_x", True),
            num("markers_y", True),
            num("marker_length_m"),
            dic,
            marker_separation_m=float(sep),
        )
    get_dictionary(dic)  # fail early on an unknown dictionary
    return b


def read_yaml_mapping(path: str | Path, what: str) -> dict:
    """The top-level mapping of a YAML ``what`` file (object, board, box); a missing file, bad YAML, a binary
    file or another top level is an :class:`ObjectFileError` naming the file."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise ObjectFileError(f"{p}: {what} file not found")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ObjectFileError(f"{p}: not valid YAML ({str(e).splitlines()[0]})") from None
    except UnicodeDecodeError:
        raise ObjectFileError(f"{p}: not a text YAML file") from None
    if not isinstance(data, dict):
        raise ObjectFileError(f"{p}: the top level must be a mapping")
    return data


def load_board_file(path: str | Path) -> BoardSpec:
    """A board YAML: the board mapping itself, or ``{board: {...}}``."""
    data = read_yaml_mapping(path, "board")
    if "board" in data and isinstance(data["board"], Mapping):
        data = data["board"]
    return board_from_dict(data, where=str(path))


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """An object and the markers fixed to it.

    markers : the markers, each with its ``T_obj_marker``; ids unique within the object's dictionary.
    board : set when the object is a ChArUco / grid board (then ChArUco corners are used when the image is given).
    """

    name: str
    dictionary: str
    markers: tuple[MarkerSpec, ...]
    board: BoardSpec | None = None
    _corners: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not self.markers:
            raise ObjectFileError(f"object '{self.name}': no markers")
        ids = [m.id for m in self.markers]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ObjectFileError(f"object '{self.name}': duplicate marker ids {dup}")
        d = get_dictionary(self.dictionary)
        n = int(d.bytesList.shape[0])
        bad = [i for i in ids if not 0 <= i < n]
        if bad:
            raise UnknownMarkerError(
                f"object '{self.name}': marker ids {bad} are not in {self.dictionary} (0..{n - 1})"
            )
        self._corners.update({m.id: m.corners_obj() for m in self.markers})

    @property
    def ids(self) -> list[int]:
        return [m.id for m in self.markers]

    def marker(self, marker_id: int) -> MarkerSpec:
        for m in self.markers:
            if m.id == marker_id:
                return m
        raise UnknownMarkerError(f"object '{self.name}' has no marker {marker_id} (has {self.ids})")

    def corners_obj(self, marker_id: int) -> np.ndarray:
        """(4, 3) corners of marker ``marker_id`` in the object frame."""
        if marker_id not in self._corners:
            raise UnknownMarkerError(f"object '{self.name}' has no marker {marker_id} (has {self.ids})")
        return self._corners[marker_id]

    def all_corners_obj(self) -> np.ndarray:
        """(4 M, 3) corners of all markers."""
        return np.concatenate([self._corners[i] for i in self.ids])

    def only(self, ids: Sequence[int]) -> ObjectModel:
        """The same object keeping only the given markers (e.g. a single-marker baseline)."""
        keep = tuple(self.marker(i) for i in ids)
        return ObjectModel(f"{self.name}[{','.join(map(str, ids))}]", self.dictionary, keep, None)

    @staticmethod
    def from_board(board: BoardSpec, name: str = "board") -> ObjectModel:
        cvb = board.cv_board()
        T_obj_board = board.T_board_obj().inverse()
        specs = []
        for mid, c in zip(np.asarray(cvb.getIds()).ravel(), cvb.getObjPoints()):
            c = T_obj_board.apply(np.asarray(c, dtype=np.float64).reshape(4, 3))
            centre = c.mean(axis=0)
            x = c[1] - c[0]
            y = c[0] - c[3]
            x, y = x / np.linalg.norm(x), y / np.linalg.norm(y)
            R = np.stack([x, y, np.cross(x, y)], axis=1)
            specs.append(MarkerSpec(int(mid), board.marker_length_m, Transform(R, centre)))
        return ObjectModel(name, board.dictionary, tuple(specs), board)


def object_from_dict(
    d: Mapping[str, Any], *, where: str = "object", default_dictionary: str | None = None
) -> ObjectModel:
    """Parse an object mapping (see the module docstring); ``default_dictionary`` applies when it names none."""
    if not isinstance(d, Mapping):
        raise ObjectFileError(f"{where}: must be a mapping")
    allowed = {"name", "dictionary", "markers", "board"}
    extra = set(d) - allowed
    if extra:
        raise ObjectFileError(f"{where}: unknown keys {sorted(extra)}; allowed {sorted(allowed)}")
    name = str(d.get("name", Path(where).stem))
    if "board" in d:
        if "markers" in d:
            raise ObjectFileError(f"{where}: give either 'markers' or 'board', not both")
        b = board_from_dict(d["board"], where=f"{where}: board")
        if "dictionary" in d and str(d["dictionary"]) != b.dictionary:
            raise ObjectFileError(f"{where}: 'dictionary' disagrees with board.dictionary")
        return ObjectModel.from_board(b, name)
    if "dictionary" not in d:
        if default_dictionary is None:
            raise ObjectFileError(f"{where}: missing 'dictionary' (e.g. DICT_6X6_250)")
        d = {**d, "dictionary": default_dictionary}
    ms = d.get("markers")
    if not isinstance(ms, list) or not ms:
        raise ObjectFileError(f"{where}: 'markers' must be a non-empty list of {{id, size_m, T_obj_marker}}")
    specs = []
    for k, m in enumerate(ms):
        w = f"{where}: markers[{k}]"
        if not isinstance(m, Mapping):
            raise ObjectFileError(f"{w}: must be a mapping")
        extra = set(m) - {"id", "size_m", "T_obj_marker"}
        if extra:
            raise ObjectFileError(f"{w}: unknown keys {sorted(extra)}")
        mid, size = m.get("id"), m.get("size_m")
        if isinstance(mid, bool) or not isinstance(mid, int):
            raise ObjectFileError(f"{w}: 'id' must be an integer, got {mid!r}")
        if isinstance(size, bool) or not isinstance(size, (int, float)):
            raise ObjectFileError(f"{w}: 'size_m' must be a number of metres, got {size!r}")
        if not np.isfinite(size) or size <= 0:
            raise ObjectFileError(f"{w}: 'size_m' must be > 0 metres (zero-size marker), got {size!r}")
        Tm = m.get("T_obj_marker", {"translation_m": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]})
        try:
            T = pose_from_dict(Tm, where=f"{w}.T_obj_marker").T
        except PoseFileError as e:
            raise ObjectFileError(str(e)) from None
        specs.append(MarkerSpec(mid, float(size), T))
    try:
        return ObjectModel(name, str(d["dictionary"]), tuple(specs))
    except (ObjectFileError, UnknownMarkerError) as e:
        raise type(e)(f"{where}: {e}") from None


def load_object_file(path: str | Path, *, default_dictionary: str | None = None) -> ObjectModel:
    """Read an object YAML (markers list or board); errors name the file and the key."""
    return object_from_dict(read_yaml_mapping(path, "object"), where=str(path), default_dictionary=default_dictionary)


def square_board_object(
    *,
    side_m: float = 0.30,
    marker_size_m: float = 0.05,
    ids: Sequence[int] = (0, 1, 2, 3),
    inset_m: float = 0.04,
    dictionary: str = "DICT_6X6_250",
    name: str = "board30",
) -> ObjectModel:
    """The benchmark object: a square board of side ``side_m`` with four markers near its corners
    (marker centres ``inset_m + size/2`` from the edges), all facing +z, object origin at the board centre."""
    c = side_m / 2 - inset_m - marker_size_m / 2
    pos = [(-c, c), (c, c), (c, -c), (-c, -c)]
    specs = tuple(
        MarkerSpec(int(i), marker_size_m, Transform.from_translation([x, y, 0.0])) for i, (x, y) in zip(ids, pos)
    )
    return ObjectModel(name, dictionary, specs)


@dataclass(frozen=True, eq=False)
class ObjectEstimate:
    """A fused object pose from one image.

    T_cam_obj : the best hypothesis. candidates : all distinct hypotheses (best first), e.g. both planar
    solutions when the object is seen head-on. n_markers / marker_ids : markers used. rms_px : reprojection RMS.
    cov : (6, 6) covariance of ``(dp [m], dtheta [rad])`` in the camera frame (see :class:`PoseCandidate`).
    """

    T_cam_obj: Transform
    candidates: tuple[PoseCandidate, ...]
    n_markers: int
    marker_ids: tuple[int, ...]
    rms_px: float
    cov: np.ndarray | None
    n_points: int

    @property
    def ambiguous(self) -> bool:
        return len(self.candidates) > 1


@dataclass(frozen=True)
class _Measurements:
    """The 2D-3D matches of one image: object points P (N, 3) m, normalised image points n (N, 2), weights w (N,);
    per marker, mean side (px) and weight (M,)."""

    P: np.ndarray
    n: np.ndarray
    w: np.ndarray
    side: np.ndarray
    w_m: np.ndarray


class ObjectPoseEstimator:
    """Fuse the visible markers of an object into one pose: one weighted robust PnP over all visible corners.

    Initial hypotheses: the two planar (IPPE) solutions over all visible corners when they are coplanar, else the
    two IPPE_SQUARE solutions of the best-seen marker carried to the object frame. The best is refined over all
    corners (Gauss-Newton, Cauchy-robust, per-marker weights); a distinct second hypothesis whose RMS is within
    ``ambiguity_ratio`` of the best is kept (unrefined) as a candidate for the tracker's temporal choice.

    Marker weight: ``w = (min side / max side) * min(1, side_px / 30)`` -- foreshortened and small markers locate
    their corners worse.
    """

    def __init__(
        self,
        obj: ObjectModel,
        camera: CameraModel,
        *,
        pixel_noise_px: float = 0.3,
        ambiguity_ratio: float = 3.0,
        use_charuco_corners: bool = True,
        prior_max_rms_px: float = 1.5,
    ) -> None:
        self.obj = obj
        self.prior_max_rms_px = float(prior_max_rms_px)
        self.camera = camera
        self.pixel_noise_px = float(pixel_noise_px)
        self.ambiguity_ratio = float(ambiguity_ratio)
        self._charuco = None
        self._ids = np.asarray(obj.ids, dtype=np.int64)
        self._corner_table = {i: obj.corners_obj(i) for i in obj.ids}
        allc = obj.all_corners_obj()
        sv = np.linalg.svd(allc - allc.mean(axis=0), compute_uv=False)
        self._planar = bool(sv[2] <= 1e-9 * max(sv[0], 1e-12))
        if use_charuco_corners and obj.board is not None and obj.board.type == "charuco":
            import cv2

            self._cv_board = obj.board.cv_board()
            self._charuco = cv2.aruco.CharucoDetector(self._cv_board)
            self._T_obj_board = obj.board.T_board_obj().inverse()

    def estimate(
        self, det: MarkerDetections, image: np.ndarray | None = None, *, prior: Transform | None = None
    ) -> ObjectEstimate | None:
        """The fused pose, or None when no marker of the object is in ``det``.

        prior : a predicted ``T_cam_obj`` (from the tracker). With two or more markers it seeds the refinement
            directly (no planar-solution search: the prediction already picks the temporally consistent basin);
            when the refined RMS exceeds ``prior_max_rms_px`` the full search runs instead.
        """
        det = self._own_markers(det)
        if det is None:
            return None
        m = self._measurements(det, image)
        if prior is not None and len(det) >= 2 and len(m.P) >= 8:
            est = self._from_prior(det, m, prior)
            if est is not None:
                return est
        cands = self._refine_seeds(self._seeds(det, m), m)
        if not cands:
            return None
        cands.sort(key=lambda k: k.rms_px)
        keep = tuple(k for k in cands if k.rms_px <= self.ambiguity_ratio * cands[0].rms_px + 0.3)
        b = keep[0]
        return ObjectEstimate(b.T, keep, len(det), tuple(int(i) for i in det.ids), b.rms_px, b.cov, b.n_points)

    def _own_markers(self, det: MarkerDetections) -> MarkerDetections | None:
        """The detections of this object's markers, one per id (of duplicates, a misdetection or a reflection,
        the larger is kept); None when there is none."""
        known = [i in self._corner_table for i in det.ids.tolist()]
        if not any(known):
            return None
        if not all(known):
            det = det.select(np.array(known))
        if len(np.unique(det.ids)) < len(det):
            order = np.argsort(-det.side_px())
            _, first = np.unique(det.ids[order], return_index=True)
            det = det.select(np.sort(order[first]))
        return det

    def _measurements(self, det: MarkerDetections, image: np.ndarray | None) -> _Measurements:
        c = det.corners_px
        sides = np.linalg.norm(c - c[:, [1, 2, 3, 0]], axis=2)
        side = sides.mean(axis=1)
        w_m = (sides.min(axis=1) / np.maximum(sides.max(axis=1), 1e-9)) * np.minimum(1.0, side / 30.0)
        P = np.concatenate([self._corner_table[int(i)] for i in det.ids])
        n = self.camera.normalize(c.reshape(-1, 2))
        w = np.repeat(w_m, 4)
        if self._charuco is not None and image is not None:
            pts = self._charuco_points(image)
            if pts is not None:
                P, n, w = pts[0], pts[1], np.ones(len(pts[0]))
        return _Measurements(P, n, w, side, w_m)

    def _from_prior(self, det: MarkerDetections, m: _Measurements, prior: Transform) -> ObjectEstimate | None:
        """The refinement from the predicted pose, or None when it fails or its RMS exceeds ``prior_max_rms_px``."""
        try:
            # Gauss-Newton converges quadratically from the prediction: stop at 10 um / 10 urad steps
            cand = refine_pose(
                m.P,
                m.n,
                prior,
                fx=self.camera.fx,
                fy=self.camera.fy,
                weights=m.w,
                pixel_noise_px=self.pixel_noise_px,
                iterations=2,
                tol=1e-5,
            )
        except ValueError:
            return None
        if cand.rms_px > self.prior_max_rms_px:
            return None
        return ObjectEstimate(
            cand.T, (cand,), len(det), tuple(int(i) for i in det.ids), cand.rms_px, cand.cov, cand.n_points
        )

    def _seeds(self, det: MarkerDetections, m: _Measurements) -> list[tuple[Transform, float]]:
        """Initial hypotheses with their reprojection RMS (px), best first, within ``ambiguity_ratio`` of the best:
        both planar solutions when the visible points are coplanar (IPPE over all of them), else both IPPE_SQUARE
        solutions of the best-seen marker carried to the object frame."""
        import cv2

        f = 0.5 * (self.camera.fx + self.camera.fy)
        seeds: list[tuple[Transform, float]] = []
        if len(det) == 1 or self._planar:
            try:
                k, rv, tv, err = cv2.solvePnPGeneric(
                    m.P, m.n.reshape(-1, 1, 2), np.eye(3), None, flags=cv2.SOLVEPNP_IPPE
                )
            except cv2.error:
                k = 0
            for i in range(int(k)):
                seeds.append((Transform.from_orthonormal(cv2.Rodrigues(rv[i])[0], tv[i]), float(err[i][0]) * f))
        if not seeds:
            best = int(np.argmax(m.side * m.w_m))
            spec = self.obj.marker(int(det.ids[best]))
            T_marker_obj = spec.T_obj_marker.inverse()
            for cand in solve_marker_pose(det.corners_px[best], spec.size_m, self.camera):
                T = cand.T @ T_marker_obj
                seeds.append((T, _reproj_rms(m.P, m.n, T, f)))
        seeds.sort(key=lambda s: s[1])
        return [s for s in seeds if s[1] <= self.ambiguity_ratio * seeds[0][1] + 0.5]

    def _refine_seeds(self, seeds: list[tuple[Transform, float]], m: _Measurements) -> list[PoseCandidate]:
        """The best seed refined over all points; the other seeds (distinct basins only) kept unrefined."""
        cands: list[PoseCandidate] = []
        for j, (T0, _) in enumerate(seeds):
            if cands and _angle_between(T0.rotation, cands[0].T.rotation) < np.radians(0.5):
                continue  # the other seed lies in the basin already refined
            # one marker: IPPE_SQUARE is already the optimum of its 4 corners, and Gauss-Newton in that flat valley
            # can jump to the other planar solution; only evaluate the covariance there. Alternative (flip)
            # hypotheses are kept unrefined: they only serve the tracker's choice.
            iters = 0 if (len(m.P) <= 4 or j > 0) else 8
            try:
                cand = refine_pose(
                    m.P,
                    m.n,
                    T0,
                    fx=self.camera.fx,
                    fy=self.camera.fy,
                    weights=m.w,
                    pixel_noise_px=self.pixel_noise_px,
                    iterations=iters,
                )
            except PerceptionError:  # too few points, divergence or a degenerate layout: the next seed
                continue
            cands.append(cand)
        return cands

    def _charuco_points(self, image: np.ndarray):
        from .markers import to_gray

        cc, ci, _, _ = self._charuco.detectBoard(to_gray(image))
        if ci is None or len(ci) < 4:
            return None
        op, ip = self._cv_board.matchImagePoints(cc, ci)
        P = self._T_obj_board.apply(np.asarray(op, dtype=np.float64).reshape(-1, 3))
        return P, self.camera.normalize(np.asarray(ip, dtype=np.float64).reshape(-1, 2)), None


def _reproj_rms(P: np.ndarray, n: np.ndarray, T: Transform, f: float) -> float:
    Pc = P @ T.rotation.T + T.translation
    if Pc[:, 2].min() <= 0:
        return float("inf")
    d = Pc[:, :2] / Pc[:, 2:3] - n
    return float(f * np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _angle_between(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = 0.5 * (np.trace(Ra.T @ Rb) - 1.0)
    return float(np.arccos(min(1.0, max(-1.0, c))))


def estimate_object_pose(
    det: MarkerDetections, obj: ObjectModel, camera: CameraModel, *, image: np.ndarray | None = None
) -> ObjectEstimate:
    """One-shot fused pose; :class:`NoMarkersError` when none of the object's markers was detected."""
    est = ObjectPoseEstimator(obj, camera).estimate(det, image)
    if est is None:
        raise NoMarkersError(
            f"no marker of object '{obj.name}' ({obj.ids}) detected; found {sorted(set(det.ids.tolist()))}"
        )
    return est
