"""Frame sources for tracking (image folders timed by a frame rate, video files) and the track runner that
turns frames into rows of ``poses.csv`` / ``poses.jsonl``."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry.fileio import atomic_write_text

from .camera import CameraModel
from .errors import ImageReadError, PerceptionError
from .markers import read_image
from .tracking import ObjectTracker, TrackedPose

__all__ = [
    "Frame",
    "image_folder_frames",
    "video_frames",
    "count_frames",
    "track_rows",
    "write_track_outputs",
    "CSV_COLUMNS",
    "IMAGE_SUFFIXES",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
CSV_COLUMNS = ["frame", "t", "state", "x", "y", "z", "qx", "qy", "qz", "qw", "n_markers"]


@dataclass(frozen=True, eq=False)
class Frame:
    """One image (H, W[, 3]) uint8 with its index, timestamp ``t`` (s) and source name."""

    index: int
    t: float
    image: np.ndarray
    name: str


def _folder_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise ImageReadError(f"{folder}: image folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise ImageReadError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def image_folder_frames(folder: str | Path, *, fps: float = 30.0) -> Iterator[Frame]:
    """Images of a folder in name order, frame ``i`` at ``t = i / fps`` seconds."""
    if not np.isfinite(fps) or fps <= 0:
        raise PerceptionError(f"fps must be > 0, got {fps}")
    for i, p in enumerate(_folder_files(Path(folder))):
        yield Frame(i, i / fps, read_image(p), p.name)


def video_frames(path: str | Path, *, fps: float | None = None) -> Iterator[Frame]:
    """Frames of a video file; timestamps from the container, or ``i / fps`` when ``fps`` is given."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise ImageReadError(f"{p}: video not found")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        raise ImageReadError(f"{p}: cannot open as a video")
    try:
        vfps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        rate = fps if fps else (vfps if vfps > 0 else 30.0)
        i = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            yield Frame(i, i / rate, img, f"{p.name}#{i}")
            i += 1
        if i == 0:
            raise ImageReadError(f"{p}: no decodable frames")
    finally:
        cap.release()


def count_frames(images: str | Path | None = None, video: str | Path | None = None) -> int | None:
    if images is not None:
        return len(_folder_files(Path(images)))
    import cv2

    cap = cv2.VideoCapture(str(video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    cap.release()
    return n or None


def _row(frame: Frame, tp: TrackedPose, latency_s: float) -> dict:
    T = tp.predict(tp.t + latency_s) if latency_s else tp.T_cam_obj
    row = {"frame": frame.index, "t": frame.t, "state": tp.state, "n_markers": tp.n_markers}
    if T is None:
        row.update({k: None for k in ("x", "y", "z", "qx", "qy", "qz", "qw")})
    else:
        q = T.quat_xyzw
        row.update(
            {
                "x": float(T.translation[0]),
                "y": float(T.translation[1]),
                "z": float(T.translation[2]),
                "qx": float(q[0]),
                "qy": float(q[1]),
                "qz": float(q[2]),
                "qw": float(q[3]),
            }
        )
    return row


def track_rows(
    frames: Iterator[Frame],
    tracker: ObjectTracker,
    *,
    latency_s: float = 0.0,
    annotate_dir: Path | None = None,
    on_frame: Callable[[], None] | None = None,
) -> Iterator[tuple[dict, dict]]:
    """Track every frame; yield ``(csv_row, json_record)``. The pose is ``T_cam_obj`` at ``t + latency_s``
    (constant-velocity prediction, to hide the camera latency)."""
    cam: CameraModel = tracker.camera
    for fr in frames:
        h, w = fr.image.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise ImageReadError(f"{fr.name}: image is {w}x{h} but the camera file is for {cam.width}x{cam.height}")
        det, est = tracker.measure(fr.image, fr.t)
        tp = tracker.update(fr.t, est)
        row = _row(fr, tp, latency_s)
        rec = dict(row)
        rec.update(
            {
                "image": fr.name,
                "t_pose": fr.t + latency_s,
                "measured": tp.measured,
                "rejected": tp.rejected,
                "marker_ids": [int(i) for i in det.ids],
                "rms_px": None if est is None else est.rms_px,
                "velocity": [float(v) for v in tp.velocity],
                "raw": None if est is None else est.T_cam_obj.to_dict("cam", tracker.obj.name),
            }
        )
        if annotate_dir is not None:
            _annotate(annotate_dir, fr, det, tp, cam)
        if on_frame:
            on_frame()
        yield row, rec


def _annotate(folder: Path, fr: Frame, det, tp: TrackedPose, cam: CameraModel) -> None:
    import cv2

    img = fr.image.copy() if fr.image.ndim == 3 else cv2.cvtColor(fr.image, cv2.COLOR_GRAY2BGR)
    if len(det):
        cv2.aruco.drawDetectedMarkers(
            img,
            [c.reshape(1, 4, 2).astype(np.float32) for c in det.corners_px],
            det.ids.reshape(-1, 1).astype(np.int32),
        )
    if tp.T_cam_obj is not None:
        rvec = cv2.Rodrigues(np.ascontiguousarray(tp.T_cam_obj.rotation))[0]
        cv2.drawFrameAxes(img, cam.K, cam.dist, rvec, tp.T_cam_obj.translation.reshape(3, 1), 0.05, 2)
    cv2.putText(img, f"{fr.index} t={fr.t:.3f} {tp.state}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1)
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / f"frame_{fr.index:06d}.png"), img)


def write_track_outputs(out_dir: str | Path, rows: list[dict], records: list[dict]) -> tuple[Path, Path]:
    """``poses.csv`` (columns :data:`CSV_COLUMNS`, empty pose fields when lost) and ``poses.jsonl``, atomically."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    wr = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    wr.writeheader()
    for r in rows:
        wr.writerow(
            {k: ("" if r.get(k) is None else (f"{r[k]:.9g}" if isinstance(r[k], float) else r[k])) for k in CSV_COLUMNS}
        )
    paths = []
    for name, text in (("poses.csv", buf.getvalue()), ("poses.jsonl", "".join(json.dumps(r) + "\n" for r in records))):
        paths.append(atomic_write_text(out / name, text))
    return paths[0], paths[1]
