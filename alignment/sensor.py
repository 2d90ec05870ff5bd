"""The sensor that measured the cloud, as the snap models it: its depth noise, and for a Kinect-class
structured-light camera its disparity steps.

``--sensor`` (config ``alignment.sensor``, manifest ``sensor``) names one:

``kinect``  a structured-light depth camera with disparity quantisation (Kinect v1, Xtion, Carmine): depth is
            ``k / j`` for whole steps ``j`` of 1/8 disparity pixel, ``k = f_ir * baseline * 8`` (580 px, 7.5 cm:
            348 px m), rounded to millimetres; axial noise ``a + b (z - z0)^2`` (the fit of docs/synthetic.md). The
            last iterations compare each raw point with its face's *expected measured* depth under these steps
            (:meth:`KinectSensor.expected_depth`; docs/alignment.md, "Raw points against the sensor's expected
            quantised depth").
``depth``   any other depth camera (time of flight, active stereo): noise growing with range, no steps.
``lidar``   a scanner: range noise of about 1 cm, whatever the range.
``none``    no sensor model: the last iterations use the plain point-to-plane residual and the tolerances are the
            configured ones.
``auto``    (default) ``kinect`` when the depths near the hint sit on the Kinect v1 disparity steps
            (:func:`detect_kinect_steps`), else ``depth`` when the cloud has a camera, ``lidar`` when only a sensor
            position is known, ``none`` without a viewpoint.

What each model changes in the snap: ``kinect`` turns on the quantisation-aware residual of the exact iterations;
every model widens the inlier and free-space tolerances to ``3 sigma`` and ``5 sigma`` of its noise at the hint's
range when that is larger than the configured ones (a LiDAR's 1 cm; a Kinect's 1-3 mm never is below 2 m).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from datasets.kinect import KinectDepthModel

from .errors import AlignmentError

__all__ = [
    "SENSORS",
    "SensorName",
    "SensorModel",
    "KinectSensor",
    "DepthSensor",
    "LidarSensor",
    "sensor_model",
    "detect_kinect_steps",
]

SensorName = Literal["auto", "kinect", "depth", "lidar", "none"]
SENSORS: tuple[str, ...] = ("auto", "kinect", "depth", "lidar", "none")


@dataclass(frozen=True)
class SensorModel:
    """A sensor's depth noise: ``sigma_z(z)`` metres at range ``z`` metres (at normal incidence). ``quantized``:
    the sensor's depths sit on disparity steps (:class:`KinectSensor`)."""

    name: str = "none"
    quantized: bool = False

    def sigma_z(self, z: np.ndarray | float, incidence_rad: np.ndarray | float = 0.0) -> np.ndarray:
        return np.zeros_like(np.asarray(z, dtype=np.float64))


@dataclass(frozen=True)
class DepthSensor(SensorModel):
    """A depth camera without disparity steps: ``sigma = a + b z^2`` (1.5 mm + 1.5 mm/m^2 by default, the order of
    time-of-flight and active-stereo cameras at 0.5-3 m)."""

    name: str = "depth"
    a_m: float = 0.0015
    b_per_m: float = 0.0015

    def sigma_z(self, z, incidence_rad=0.0):
        z = np.asarray(z, dtype=np.float64)
        return self.a_m + self.b_per_m * z * z


@dataclass(frozen=True)
class LidarSensor(SensorModel):
    """A scanner: range noise ``sigma`` (1 cm by default, a spinning LiDAR's), whatever the range."""

    name: str = "lidar"
    sigma_m: float = 0.01

    def sigma_z(self, z, incidence_rad=0.0):
        return np.full_like(np.asarray(z, dtype=np.float64), self.sigma_m)


@dataclass(frozen=True)
class KinectSensor(KinectDepthModel, SensorModel):
    """A Kinect-v1-class structured-light camera: disparity quantised to 1/``subpixel`` px with the IR camera's
    focal length ``disparity_focal_px`` and the projector ``baseline_m``, depth rounded to ``depth_unit_m``, axial
    noise ``a + b (z - z0)^2 + c / sqrt(z) theta^2 / (pi/2 - theta)^2`` at incidence ``theta``: the depth formation
    of :class:`datasets.kinect.KinectDepthModel` (its ``sigma_z``, ``disparity_scale`` and ``expected_depth``, the
    model the synthetic camera draws its noise from). Its depth steps are ``z^2 / k`` with ``k =
    disparity_focal_px * baseline_m * subpixel`` = 348 px m: 2.9 mm at 1 m, 6.0 mm at 1.45 m, the steps of the
    recorded Kinect scenes (PCL milk scene, LM-O)."""

    name: str = "kinect"
    quantized: bool = True


_MODELS: dict[str, SensorModel] = {
    "kinect": KinectSensor(),
    "depth": DepthSensor(),
    "lidar": LidarSensor(),
    "none": SensorModel(),
}


def sensor_model(name: str | SensorModel) -> SensorModel:
    """The model of a sensor name (``kinect``, ``depth``, ``lidar``, ``none``); a :class:`SensorModel` is returned
    as given. ``auto`` is resolved per snap (:func:`detect_kinect_steps`), not here."""
    if isinstance(name, SensorModel):
        return name
    if name not in _MODELS:
        raise AlignmentError(f"unknown sensor {name!r}; choose one of {', '.join(SENSORS)}")
    return _MODELS[name]


def detect_kinect_steps(z: np.ndarray, *, k: float = KinectSensor().disparity_scale(525.0)) -> bool:
    """Whether depths ``z`` (N,) metres along a camera's axis sit on the Kinect v1 disparity steps ``k / j``.

    In bands of depth (0.7-2.5 m, where a step exceeds the millimetre rounding), the distinct depth values are
    compared with the steps' spacing ``z^2 / k``: a Kinect gives distinct values at that spacing (2.9 mm at 1 m),
    another depth camera many more (millimetre rounding, or none). ``kinect`` when, over the bands with at least
    200 points, the median ratio of the observed spacing to ``z^2 / k`` is within 0.75-1.35."""
    z = np.asarray(z, dtype=np.float64).ravel()
    z = z[np.isfinite(z) & (z >= 0.7) & (z <= 2.5)]
    if len(z) > 40000:  # every step of a 10 cm band is still there (a few dozen), at a fraction of the sorting
        z = z[:: len(z) // 20000]
    if len(z) < 200:
        return False
    ratios = []
    for lo in np.arange(0.7, 2.5, 0.1):
        band = z[(z >= lo) & (z < lo + 0.1)]
        if len(band) < 200:
            continue
        u = np.unique(np.round(band, 6))
        if len(u) < 3:
            continue
        gap = float(np.median(np.diff(u)))
        zc = float(np.median(band))
        ratios.append(gap / (zc * zc / k))
    return bool(ratios) and 0.75 <= float(np.median(ratios)) <= 1.35
