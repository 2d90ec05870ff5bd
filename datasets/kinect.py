"""How a Kinect-v1-class structured-light camera forms depth: axial noise, then disparity steps, then millimetres.

One model, two users: the synthetic camera draws its noise from it (:class:`datasets.synthetic.KinectNoise`), and
the snap predicts what such a camera measures with it (:class:`alignment.sensor.KinectSensor`), so the two cannot
drift apart.

- Axial noise ``sigma_z = a + b (z - z0)^2 + c / sqrt(z) * theta^2 / (pi/2 - theta)^2`` metres at depth ``z`` and
  incidence ``theta`` (the form of Nguyen, Izadi, Lovell 2012, without the quantisation they fold in: a = 1.0 mm,
  b = 0.5 mm/m^2, z0 = 0.4 m, c = 0.05 mm, fitted to recorded Kinect-class tables, docs/synthetic.md).
- Disparity ``d = k / z`` quantised to whole steps ``j`` of 1/``subpixel`` pixel, ``k = f_ir * baseline *
  subpixel`` (580 px, 7.5 cm, 8: 348 px m), so depth takes the values ``k / j``: steps of ``z^2 / k``, 2.9 mm at
  1 m and 6.0 mm at 1.45 m, the steps of the recorded Kinect scenes (PCL milk scene, LM-O).
- Depth delivered in whole ``depth_unit_m`` (OpenNI's millimetres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["KinectDepthModel"]


@dataclass(frozen=True)
class KinectDepthModel:
    """The depth formation's parameters (metres, pixels) and what follows from them (module docstring)."""

    axial_a_m: float = 0.0010
    axial_b_per_m: float = 0.0005
    axial_z0_m: float = 0.4
    axial_angle_c_m: float = 0.00005
    baseline_m: float = 0.075
    subpixel: int = 8
    disparity_focal_px: float | None = 580.0  # the IR camera's focal length (None: the depth camera's own fx)
    depth_unit_m: float = 0.001

    def sigma_z(self, z: np.ndarray | float, incidence_rad: np.ndarray | float = 0.0) -> np.ndarray:
        """Axial standard deviation (metres) at depth ``z`` (metres) and incidence angle (radians)."""
        z = np.asarray(z, dtype=np.float64)
        th = np.clip(np.asarray(incidence_rad, dtype=np.float64), 0.0, np.radians(85.0))
        angle = self.axial_angle_c_m / np.sqrt(np.maximum(z, 1e-3)) * th**2 / (np.pi / 2 - th) ** 2
        return self.axial_a_m + self.axial_b_per_m * (z - self.axial_z0_m) ** 2 + angle

    def disparity_scale(self, focal_px: float) -> float:
        """``k`` (px m), depth ``k / j`` on disparity step ``j``: the IR focal length (``disparity_focal_px``, else
        the depth camera's ``focal_px``) x baseline x subpixel."""
        return (self.disparity_focal_px or focal_px) * self.baseline_m * self.subpixel

    def expected_depth(
        self, z: np.ndarray, incidence_rad: np.ndarray | float = 0.0, *, focal_px: float = 525.0, span: int = 4
    ) -> tuple[np.ndarray, np.ndarray]:
        """(mean, slope): the expected *measured* depth of a surface at true depth ``z`` (metres) seen at
        ``incidence_rad``, and its derivative d mean / d z: the axial noise, then the rounding to a disparity step
        and to ``depth_unit_m``, summed over the ``2 span + 1`` steps nearest to ``z`` (lateral jitter and
        dropouts left out). The compiled exact iterations evaluate the same sums
        (:func:`alignment.kernels.expected_depth`).

        Why: the depth steps (2-6 mm at 0.6-1.5 m) are wider than the noise before them (about 1 mm), so the
        noise does not dither them away. A face that spans less than a step lands on one level, and a fit to the
        measured points tilts it by tenths of a degree (docs/alignment.md). Comparing a measurement with this
        expectation, rather than with the surface itself, removes that bias."""
        from scipy.special import ndtr

        z = np.asarray(z, dtype=np.float64)
        sig = np.maximum(self.sigma_z(z, incidence_rad), 1e-6)
        k = self.disparity_scale(focal_px)
        j0 = np.round(k / np.maximum(z, 1e-3))[..., None]
        j = np.maximum(j0 + np.arange(-span, span + 1), 1.0)
        if np.all(j0 - span >= 1.0):
            # the levels' interval bounds are shared: level j spans k / (j + 0.5) .. k / (j - 0.5), and j + 0.5 is
            # (j + 1) - 0.5 exactly, so each bound's normal CDF and density are evaluated once (the same numbers)
            e = (k / (j0 + np.arange(-span, span + 2) - 0.5) - z[..., None]) / sig[..., None]
            cdf, pdf = ndtr(e), np.exp(-0.5 * e * e)
            P = cdf[..., :-1] - cdf[..., 1:]
            dP = (pdf[..., 1:] - pdf[..., :-1]) / (math.sqrt(2.0 * math.pi) * sig[..., None])
        else:  # levels clamped at 1 (depths far beyond the sensor's range): bound by bound
            a = (k / (j - 0.5) - z[..., None]) / sig[..., None]  # the depth interval that rounds to level j
            b = (k / (j + 0.5) - z[..., None]) / sig[..., None]
            P = ndtr(a) - ndtr(b)
            dP = (np.exp(-0.5 * b * b) - np.exp(-0.5 * a * a)) / (math.sqrt(2.0 * math.pi) * sig[..., None])
        lev = k / j
        if self.depth_unit_m > 0:
            lev = np.round(lev / self.depth_unit_m) * self.depth_unit_m
        tot = np.maximum(P.sum(axis=-1), 1e-12)
        return (P * lev).sum(axis=-1) / tot, (dP * lev).sum(axis=-1) / tot
