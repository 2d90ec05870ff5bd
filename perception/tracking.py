"""Tracking the object pose over time: a constant-velocity filter on SE(3), outlier gating, the planar-flip
choice by temporal consistency, lost / reacquired states, and prediction to the current time.

State: pose ``T_cam_obj`` (position ``p`` [m], rotation ``R``), linear velocity ``v`` [m/s] and angular velocity
``w`` [rad/s], all in the camera frame. The filter runs on the 12-dof error ``(dp, dtheta, dv, dw)`` with the left
perturbation ``R = exp(dtheta) R_hat`` (the same one :func:`perception.markers.refine_pose` uses for its
covariance, so PnP covariances are the measurement noise directly).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from geometry import Transform, exp_so3, log_so3

from .camera import CameraModel
from .config import PerceptionConfig
from .markers import MarkerDetections, MarkerDetector, PoseCandidate
from .objects import ObjectEstimate, ObjectModel, ObjectPoseEstimator

__all__ = ["TrackState", "TrackedPose", "PoseFilter", "ObjectTracker"]

TrackState = Literal["searching", "tracking", "coasting", "lost", "reacquired"]


@dataclass(frozen=True, eq=False)
class TrackedPose:
    """The tracker's output for one frame.

    t : image timestamp (s). state : searching | tracking | coasting | lost | reacquired.
    T_cam_obj : filtered pose at ``t`` (None while searching or lost).
    velocity : (6,) ``(v [m/s], w [rad/s])`` in the camera frame.
    n_markers : markers used by the accepted measurement this frame (0 when none was accepted).
    measured : a measurement existed this frame; rejected : it was gated out as an outlier.
    raw : the per-frame estimate before filtering (None when no marker was seen).
    """

    t: float
    state: TrackState
    T_cam_obj: Transform | None
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(6))
    n_markers: int = 0
    measured: bool = False
    rejected: bool = False
    raw: ObjectEstimate | None = None
    cov: np.ndarray | None = None

    def predict(self, t: float) -> Transform | None:
        """Constant-velocity prediction of the pose at time ``t`` (s), e.g. now, to hide camera latency."""
        if self.T_cam_obj is None:
            return None
        dt = float(t) - self.t
        R = exp_so3(self.velocity[3:] * dt) @ self.T_cam_obj.rotation
        return Transform.from_orthonormal(R, self.T_cam_obj.translation + self.velocity[:3] * dt)


class PoseFilter:
    """Constant-velocity error-state Kalman filter on SE(3) with Mahalanobis gating.

    Parameters
    ----------
    accel_noise_m_s2, ang_accel_noise_rad_s2 : white-noise acceleration densities (process noise).
    gate_chi2 : innovations with ``y^T S^-1 y`` above this (6 dof) are rejected as outliers.
    reinit_after_rejections : this many consecutive rejected but mutually consistent fixes re-seed the filter
        (the object really moved, e.g. it was bumped).
    lost_after_s : without an accepted fix for longer than this, the track is lost.
    min_meas_std_m, min_meas_std_rad : floors on the measurement standard deviation (model error).
    merge_deg : two gated candidates closer than this are merged rather than chosen between (0: never; merging
        biases the pose whenever the true pose is not midway between the two planar solutions).
    """

    def __init__(
        self,
        *,
        accel_noise_m_s2: float = 0.2,
        ang_accel_noise_rad_s2: float = 0.5,
        gate_chi2: float = 22.46,
        reinit_after_rejections: int = 5,
        lost_after_s: float = 0.5,
        min_meas_std_m: float = 2e-4,
        min_meas_std_rad: float = 2e-3,
        merge_deg: float = 0.0,
    ) -> None:
        self.qa = float(accel_noise_m_s2) ** 2
        self.qw = float(ang_accel_noise_rad_s2) ** 2
        self.gate_chi2 = float(gate_chi2)
        self.reinit_after = int(reinit_after_rejections)
        self.lost_after_s = float(lost_after_s)
        self.floor = np.diag([min_meas_std_m**2] * 3 + [min_meas_std_rad**2] * 3)
        self.merge_deg = float(merge_deg)
        self._fq_dt: float | None = None
        self.reset()

    def reset(self) -> None:
        self.t: float | None = None
        self.p = np.zeros(3)
        self.R = np.eye(3)
        self.v = np.zeros(3)
        self.w = np.zeros(3)
        self.P = np.eye(12)
        self.t_fix: float | None = None
        self.ever_fixed = False
        self._rejected: list[PoseCandidate] = []

    @property
    def initialized(self) -> bool:
        return self.t is not None

    @property
    def lost(self) -> bool:
        return self.t_fix is not None and self.t is not None and (self.t - self.t_fix) > self.lost_after_s

    def _FQ(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self._fq_dt != dt:
            F = np.eye(12)
            F[0:3, 6:9] = F[3:6, 9:12] = np.eye(3) * dt
            Q = np.zeros((12, 12))
            for blk, q in ((0, self.qa), (3, self.qw)):
                i, j = slice(blk, blk + 3), slice(blk + 6, blk + 9)
                Q[i, i] = np.eye(3) * q * dt**3 / 3
                Q[i, j] = Q[j, i] = np.eye(3) * q * dt**2 / 2
                Q[j, j] = np.eye(3) * q * dt
            self._fq_dt, self._fq = dt, (F, Q)
        return self._fq

    def _propagate(self, t: float) -> None:
        dt = float(t) - float(self.t)
        if dt < 0:
            raise ValueError(f"timestamps go backwards: {t} after {self.t}")
        if dt == 0:
            return
        self.p = self.p + self.v * dt
        self.R = exp_so3(self.w * dt) @ self.R
        F, Q = self._FQ(dt)
        self.P = F @ self.P @ F.T + Q
        self.t = float(t)

    def pose(self) -> Transform:
        return Transform.from_orthonormal(self.R, self.p)

    def pose_at(self, t: float) -> Transform:
        """Constant-velocity prediction at ``t`` without changing the filter."""
        dt = float(t) - float(self.t)
        return Transform.from_orthonormal(exp_so3(self.w * dt) @ self.R, self.p + self.v * dt)

    def _meas_cov(self, c: PoseCandidate) -> np.ndarray:
        if c.cov is not None:
            return self.floor + 0.5 * (c.cov + c.cov.T)
        return self.floor

    def _innovation(self, c: PoseCandidate) -> tuple[np.ndarray, np.ndarray, float]:
        y = np.concatenate([c.T.translation - self.p, log_so3(c.T.rotation @ self.R.T)])
        S = self.P[:6, :6] + self._meas_cov(c)
        d2 = float(y @ np.linalg.solve(S, y))
        return y, S, d2

    def _seed(self, t: float, c: PoseCandidate) -> None:
        self.t = float(t)
        self.p = np.array(c.T.translation)
        self.R = np.array(c.T.rotation)
        self.v = np.zeros(3)
        self.w = np.zeros(3)
        self.P = np.zeros((12, 12))
        self.P[:6, :6] = self._meas_cov(c)
        self.P[6:9, 6:9] = np.eye(3) * 0.3**2  # unknown initial motion: 0.3 m/s, 1 rad/s (1 sigma)
        self.P[9:12, 9:12] = np.eye(3) * 1.0**2
        self.t_fix = float(t)
        self._rejected = []

    @staticmethod
    def merge(a: PoseCandidate, b: PoseCandidate) -> PoseCandidate:
        """Moment-matched merge of two planar-ambiguity candidates that the measurement cannot tell apart:
        the geodesic midpoint, with the covariance widened by their spread."""
        d = np.concatenate([b.T.translation - a.T.translation, log_so3(b.T.rotation @ a.T.rotation.T)])
        R = exp_so3(0.5 * d[3:]) @ a.T.rotation
        T = Transform.from_orthonormal(R, a.T.translation + 0.5 * d[:3])
        ca = a.cov if a.cov is not None else np.zeros((6, 6))
        cb = b.cov if b.cov is not None else np.zeros((6, 6))
        return PoseCandidate(T, max(a.rms_px, b.rms_px), 0.5 * (ca + cb) + 0.25 * np.outer(d, d), a.n_points)

    def step(self, t: float, candidates: Sequence[PoseCandidate] = ()) -> tuple[TrackState, bool, PoseCandidate | None]:
        """Advance to ``t`` and fuse the best consistent candidate (if any).

        Returns ``(state, rejected, used_candidate)``. With several candidates (the planar ambiguity) the one
        with the smallest Mahalanobis distance to the prediction is used; when two pass the gate and lie within
        ``merge_deg`` of each other (the head-on case, where neither can be trusted), their moment-matched merge
        is used instead of guessing. At (re)initialisation: the lowest reprojection error (or the merge).
        """
        cands = list(candidates)
        was_lost = (not self.initialized) or self.lost
        if was_lost:
            if not cands:
                if self.initialized:
                    self._propagate(t)
                return ("lost" if self.ever_fixed else "searching"), False, None
            cands.sort(key=lambda k: k.rms_px)
            c = cands[0]
            if len(cands) > 1 and (c.T.inverse() @ cands[1].T).angle < np.radians(self.merge_deg):
                c = self.merge(c, cands[1])
            state: TrackState = "reacquired" if self.ever_fixed else "tracking"
            self._seed(t, c)
            self.ever_fixed = True
            return state, False, c
        self._propagate(t)
        if not cands:
            return ("lost" if self.lost else "coasting"), False, None
        scored = sorted(((self._innovation(c), c) for c in cands), key=lambda s: s[0][2])
        (y, S, d2), c = scored[0]
        if (
            len(scored) > 1
            and scored[1][0][2] <= self.gate_chi2
            and d2 <= self.gate_chi2
            and (c.T.inverse() @ scored[1][1].T).angle < np.radians(self.merge_deg)
        ):
            c = self.merge(c, scored[1][1])
            y, S, d2 = self._innovation(c)
        if d2 > self.gate_chi2:
            # outlier: keep coasting, but re-seed when several rejected fixes agree with each other
            best = min(cands, key=lambda k: k.rms_px)
            if self._rejected and (self._rejected[-1].T.inverse() @ best.T).angle > np.radians(10):
                self._rejected = []
            self._rejected.append(best)
            if len(self._rejected) >= self.reinit_after:
                self._seed(t, best)
                return "reacquired", False, best
            return ("lost" if self.lost else "coasting"), True, None
        self._rejected = []
        K = self.P[:, :6] @ np.linalg.inv(S)
        dx = K @ y
        self.p = self.p + dx[0:3]
        self.R = exp_so3(dx[3:6]) @ self.R
        self.v = self.v + dx[6:9]
        self.w = self.w + dx[9:12]
        P = self.P - K @ self.P[:6, :]
        self.P = 0.5 * (P + P.T)
        self.t_fix = float(t)
        return ("reacquired" if was_lost and self.ever_fixed else "tracking"), False, c


class ObjectTracker:
    """Detect -> fuse -> filter, frame by frame. ``process(image, t)`` returns a :class:`TrackedPose`.

    While the track is good, markers are searched only in a window around where the predicted pose puts them
    (``roi_tracking``), falling back to the full image when the window finds none.
    """

    def __init__(
        self,
        obj: ObjectModel,
        camera: CameraModel,
        *,
        detector: MarkerDetector | None = None,
        pose_filter: PoseFilter | None = None,
        pixel_noise_px: float = 0.3,
        roi_tracking: bool = True,
        roi_margin_px: int = 48,
    ) -> None:
        self.obj = obj
        self.camera = camera
        self.detector = detector or MarkerDetector(obj.dictionary)
        self.estimator = ObjectPoseEstimator(obj, camera, pixel_noise_px=pixel_noise_px)
        self.filter = pose_filter or PoseFilter()
        self.roi_tracking = bool(roi_tracking)
        self.roi_margin_px = int(roi_margin_px)
        self._corners = obj.all_corners_obj()
        self._t_last: float | None = None
        self.n_roi = 0
        self.n_full = 0

    def reset(self) -> None:
        self.filter.reset()
        self._t_last = None

    def _prediction(self, t: float) -> Transform | None:
        """The predicted pose at ``t`` while the track is good (a fix within the last 0.2 s), else None."""
        f = self.filter
        if not (f.initialized and not f.lost and f.t_fix is not None and t - f.t_fix < 0.2):
            return None
        return f.pose_at(t)

    def _roi(self, T: Transform) -> tuple[tuple[int, int, int, int], float] | None:
        """The search window around the markers at the predicted pose and their smallest side (px)."""
        P = T.apply(self._corners)
        if P[:, 2].min() <= 0.05:
            return None
        uv = self.camera.project(P)
        lo = uv.min(axis=0) - self.roi_margin_px
        hi = uv.max(axis=0) + self.roi_margin_px
        if hi[0] < 0 or hi[1] < 0 or lo[0] > self.camera.width or lo[1] > self.camera.height:
            return None
        q = uv.reshape(-1, 4, 2)
        side = float(np.linalg.norm(q - q[:, [1, 2, 3, 0]], axis=2).mean(axis=1).min())
        return (int(lo[0]), int(lo[1]), int(np.ceil(hi[0])), int(np.ceil(hi[1]))), side

    def measure(self, image: np.ndarray, t: float | None = None) -> tuple[MarkerDetections, ObjectEstimate | None]:
        """Detections and the fused per-frame estimate (no filtering). With ``t`` and a good track, markers are
        searched near the prediction first and the prediction seeds the pose refinement."""
        prior = self._prediction(t) if t is not None else None
        roi = self._roi(prior) if (prior is not None and self.roi_tracking) else None
        det = self.detector.detect(image, roi=roi[0], expected_side_px=roi[1]) if roi is not None else None
        if det is not None and len(det):
            self.n_roi += 1
        else:
            det = self.detector.detect(image)
            self.n_full += 1
        return det, self.estimator.estimate(det, image, prior=prior)

    def process(self, image: np.ndarray, t: float) -> TrackedPose:
        """One frame at timestamp ``t`` (s, non-decreasing)."""
        t = float(t)
        if self._t_last is not None and t < self._t_last:
            raise ValueError(f"frame timestamps go backwards: {t} after {self._t_last}")
        self._t_last = t
        _, est = self.measure(image, t)
        return self.update(t, est)

    def update(self, t: float, est: ObjectEstimate | None) -> TrackedPose:
        """Filter a per-frame estimate (None: nothing seen)."""
        state, rejected, used = self.filter.step(t, est.candidates if est is not None else ())
        f = self.filter
        if state in ("searching", "lost"):
            return TrackedPose(t, state, None, np.zeros(6), 0, est is not None, rejected, est, None)
        return TrackedPose(
            t,
            state,
            f.pose(),
            np.concatenate([f.v, f.w]),
            est.n_markers if used is not None and est else 0,
            est is not None,
            rejected,
            est,
            f.P.copy(),
        )


def tracker_from_config(obj: ObjectModel, camera: CameraModel, settings: PerceptionConfig) -> ObjectTracker:
    """Detect -> fuse -> filter for ``obj`` with the ``perception`` section's detector, pose-filter and window
    search settings (``ugm track`` and the co-manipulation loop)."""
    f = settings.filter
    return ObjectTracker(
        obj,
        camera,
        detector=MarkerDetector(obj.dictionary, corner_refinement=settings.corner_refinement),
        pose_filter=PoseFilter(
            accel_noise_m_s2=f.accel_noise_m_s2,
            ang_accel_noise_rad_s2=f.ang_accel_noise_rad_s2,
            gate_chi2=f.gate_chi2,
            reinit_after_rejections=f.reinit_after_rejections,
            lost_after_s=f.lost_after_s,
        ),
        pixel_noise_px=f.pixel_noise_px,
        roi_tracking=settings.roi_tracking,
        roi_margin_px=settings.roi_margin_px,
    )
