"""``snap(cloud, template, T_cam_obj_hint)``: put an operator-hinted template onto the cloud and say whether to
trust it.

Steps (each public elsewhere): crop a box around the hint, remove the dominant plane, downsample, normals
(:mod:`alignment.preprocess`); register with the chosen method (:mod:`alignment.icp`); verify the pose and
turn its features into a calibrated confidence (:mod:`alignment.verify`).

Methods
-------
``baseline``  the seed's method: Open3D point-to-point ICP from the hint, the full template (uniformly sampled,
              hidden side included), up to 500 iterations.
``kiss``      kiss-icp's registration (voxel hash map, robust kernel) from the hint, full template.
``default``   visibility-aware template (ray-cast from the camera at the current guess, re-cast at every
              coarse-to-fine stage), robust (Tukey) point-to-plane ICP with correspondence distances 8 -> 2 cm,
              then scene-to-model point-to-plane stages (1 cm, 5 mm) against the template's outer surface (the
              chosen pose's last 3 iterations paired exactly with its faces, on the raw measured points, each
              compared with the sensor's expected quantised depth of its face);
              when the verification score of the refined hint is low: more hypotheses (a translation search by
              3-D cross-correlation of occupancy grids, rotations about the symmetry / viewing axes), tried in
              the order of their overlay times a prior on their distance and turn from the hint
              (``hint_sigma_m``, ``hint_sigma_deg``), kept by the score, stopped at the first pose whose
              confidence reaches the trust model's stop threshold (``stop_when_trusted``); and a global FPFH +
              RANSAC fallback in the crop only when the score still says the local result is wrong. A template
              face found resting on the removed plane is seated on it before the last iterations, which then
              only slide and turn it in the plane (:mod:`alignment.support`).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from cachetools import LRUCache, cached

from datasets.camera import Camera
from datasets.types import Cloud
from geometry import Transform, TransformError, pose_error

from .errors import AlignmentError, HintError, ObjectNotInViewError
from .preprocess import Prepared, prepare_scene, voxel_downsample
from .render import Renderer, View
from .sensor import SensorModel, detect_kinect_steps, sensor_model
from .templates import Template, geometry_key, get_template
from .verify import Features, TrustModel, compute_features, hint_move, load_trust_model

__all__ = ["AlignmentResult", "snap", "Method", "METHODS", "SnapParams", "as_hint"]

Method = Literal["baseline", "kiss", "default"]
METHODS: tuple[str, ...] = ("baseline", "kiss", "default")


@dataclass(frozen=True)
class SnapParams:
    """Tuning of :func:`snap` (metres, counts). The defaults are the ones the benchmark measured."""

    crop_margin_m: float = 0.35  # covers the benchmark's worst guess (31 units -> up to 31 cm of translation)
    voxel_m: float = 0.008  # coarse target (whole crop)
    fine_voxel_m: float = 0.0025  # fine target (around the current pose)
    remove_plane: bool = True
    plane_distance_m: float = 0.012
    min_crop_points: int = 50
    inlier_m: float = 0.01  # fitness / RMSE threshold
    depth_tol_m: float = 0.02  # free-space check tolerance
    # the free-space check looks for a return this many pixels around each template pixel before calling it free
    # space, and fitness and depth agreement leave out the template points something in front hides
    # (alignment.verify.compute_features)
    free_space_window_px: int = 2
    occlusion_aware: bool = True
    occlusion_min_seen: float = 0.3  # ... unless fewer than this share of them is in view (a pose far behind)
    coarse_points: int = 600  # visible template points per coarse view
    fine_points: int = 1500  # ... per fine view
    coarse_stages: tuple[tuple[float, int], ...] = ((0.08, 10), (0.04, 10))
    # the first coarse stage moves the template without turning it (icp.point_to_plane_icp(translation_only=))
    coarse_translation_first: bool = True
    # (max correspondence distance m, iterations): template-to-scene nearest-neighbour pairs on the full-resolution
    # points near the pose, with a point-to-point term that resists sliding along faces
    fine_stages: tuple[tuple[float, int], ...] = ((0.02, 8),)
    # (max correspondence distance m = Tukey cut-off, iterations): scene-to-model pairs (icp.scene_to_model_icp)
    model_stages: tuple[tuple[float, int], ...] = ((0.01, 10), (0.005, 10))
    # without a viewpoint there is no visible template to pair from: scene-to-model stages at these distances take
    # the place of the coarse and fine template-to-scene stages (alignment.viewpoint)
    viewless_stages: tuple[tuple[float, int], ...] = ((0.04, 10), (0.02, 10))
    model_voxel_m: float = 0.004  # scene points for the scene-to-model stages: the crop near the pose, this voxel
    model_max_points: int = 4000  # ... thinned evenly to at most this many
    model_final_points: int = 8000  # ... except the last stage of a full refinement (the last millimetres)
    # the chosen pose's last iterations pair exactly with the template's faces (alignment.surface.ClosestOnMesh;
    # mesh templates only): the nearest outer-surface *sample* near a crease lies on the other face and biases
    # the pose by tenths of a degree. A scene point that the template would hide from the camera pairs with the
    # hiding face along its ray (exact_occlusion): it can only have been seen there, pushed by the depth noise.
    # docs/alignment.md, Decisions, "The last iterations" has the from-the-truth counts behind both.
    exact_iters: int = 3
    exact_occlusion: bool = True
    # scene points for those iterations. 6000 leverage-chosen points (below) fit as well as 8000 and cost what
    # 8000 evenly thinned ones do; 8000 chosen ones put the benchmark's median at the 0.15 s target
    # (docs/alignment.md, "The exact iterations' points are chosen by leverage")
    exact_points: int = 6000
    # ... the raw measured points, not the 4 mm voxel centroids (exact_raw: centroids average over depth
    # levels), each compared with the expected *measured* depth of its face under the Kinect-class sensor's
    # disparity quantisation (exact_quantization; icp.scene_to_model_icp(quantization=...)): a face narrower
    # than one depth step is flattened onto one level, and its tilt is lost otherwise (docs/alignment.md, "Raw
    # points against the sensor's expected quantised depth"). Set exact_quantization False for a sensor without
    # Kinect-style disparity steps.
    exact_raw: bool = True
    exact_quantization: bool = True
    # the exact_points are chosen for their leverage (icp.informative_subset): half of them the points with the
    # largest share of the fit's information (edges, side faces, handles), half the rest thinned evenly; 0 thins
    # them all evenly. A door panel's in-plane turn rests on its edges and handle, a few per cent of its points,
    # which even thinning mostly drops. Shares of 0.25 and 0.75 fit like 0.5 (docs/alignment.md)
    exact_leverage_share: float = 0.5
    # a template face found resting on the removed plane (alignment.support: facing it within
    # support_max_tilt_deg, the template's lowest part, within support_max_gap_m of it) is seated on the plane
    # and the last stages only slide and turn it there
    support_contact: bool = True
    support_max_gap_m: float = 0.015
    support_max_tilt_deg: float = 10.0
    # in-plane scene-to-model stages on the seated pose. The seat moves it by the tilt it removed, millimetres,
    # so one 5 mm stage is enough: a 1 cm stage before it changes no success in 500 calibration scenes (seeds
    # 2000 and 3000) and costs about 4 % more CPU (docs/alignment.md, "Resting contact")
    support_stages: tuple[tuple[float, int], ...] = ((0.005, 10),)
    # largest rise of the fit's robust cost when held (icp.scene_to_model_cost_rise), in residual variances:
    # resting successes rise by 131 at most on calibration seeds 1000 and 2000, a valve knocked off its wall by
    # 10 800 (docs/alignment.md, "The data must agree")
    support_max_cost_rise: float = 500.0
    surface_spacing_m: float = 0.003  # outer-surface sample spacing of the template (alignment.surface)
    accept_score: float = 0.7  # refined hint good enough (and free space below accept_free_space): stop there
    accept_free_space: float = 0.03
    fallback_score: float = 0.35  # below this after the hypotheses: run FPFH + RANSAC
    max_shift_from_hint_m: float = 0.40  # candidates farther from the hint are implausible (guesses: <= 31 cm)
    # the hint's translation uncertainty (1 sigma, m): the hypotheses are ranked by their overlay times a Gaussian
    # prior on their distance from the hint, so in clutter a neighbour that overlays better but lies far from where
    # the operator put the template is refined after the near candidates, not instead of them (0: no prior)
    hint_sigma_m: float = 0.15
    stop_when_trusted: bool = True  # the hypotheses stop at the first pose at the trust model's stop threshold
    # calibration only: at every pose the stop rule asks the trust model about, also finish the snap from there
    # (polish, seat, exact iterations) and keep that pose with its features (AlignmentResult.stops): the poses a
    # stopped search returns, which a whole search (stop_when_trusted off) never returns itself
    record_stops: bool = False
    hint_sigma_deg: float = 20.0  # ... and its rotation uncertainty (1 sigma, deg): a turned hypothesis's prior
    # a hypothesis starts where the template overlays the scene (within a 2 cm cell): its coarse stages pair no
    # farther than this share of the template's radius, since farther pairs in clutter are the neighbours'
    local_corr_share: float = 0.5
    max_turn_from_hint_deg: float = 45.0  # ... and turned farther (guesses: <= 31 deg), symmetry-aware
    polish: bool = True  # local search around the chosen pose (itself and the best translation peak <= 8 cm)
    # ... unless its score is already this high: from the guesses on calibration seeds 1000-3000 (620 scenes),
    # 0.9 keeps every success of 0.97 at 11-14 % less CPU, while 0.85 loses a door panel and no polish 3 snaps
    # in 550 (docs/alignment.md, "Polish below a score of 0.9")
    polish_below_score: float = 0.9
    # ... and only for a template that is mostly large flat faces (Template.flat_share at least this; a point-cloud
    # template, which has no faces, is polished): the polish undoes a slide along a face, which a curved template
    # does not make. On calibration clutter seed 7000 (372 snaps, LM-O's scanned meshes) it changed no success at
    # 12 % of the median CPU; on synthetic seed 2000 the 14 snaps it changed were boxes, doors and cinder blocks
    # (docs/alignment.md, "Polish only flat templates"). None: polish every template
    polish_flat_share: float | None = 0.5
    polish_peaks: int = 1  # translation peaks among the candidates
    polish_turn_deg: float = 0.0  # turns about z among the candidates (0: none)
    polish_max_shift_m: float = 0.08
    polish_stages: tuple[tuple[float, int], ...] = ((0.01, 6), (0.005, 6))  # light scene-to-model refinement
    polish_points: int = 1500  # ... on this many scene points
    n_translation_peaks: int = 4  # per rotation hypothesis
    rotation_step_deg: float = 20.0  # rotation hypotheses: +- this about each object axis
    max_hypotheses: int = 6  # refined at most, best correlation first
    normal_balance: float = 0.5  # normal-space weighting power (0 = off), see icp.normal_space_weights
    point_weight: float = 0.2  # point-to-point term added to point-to-plane (resists sliding along faces)
    baseline_points: int = 2000
    baseline_max_corr_m: float = 0.05
    baseline_iterations: int = 500
    kiss_max_corr_m: float = 0.05
    kiss_iterations: int = 500


@dataclass(frozen=True, eq=False)
class AlignmentResult:
    """The outcome of :func:`snap`.

    Attributes
    ----------
    T_cam_obj : the snapped pose (object frame -> camera frame).
    fitness : share of the template's *visible* points (at ``T_cam_obj``) with a scene point within ``inlier_m``.
    inlier_rmse : RMS distance of those inlier pairs, metres.
    iterations : ICP iterations run in total (all stages and hypotheses).
    time_s : wall time of the snap, seconds (crop to verdict).
    trusted : ``confidence >= threshold`` of the trust model.
    confidence : calibrated probability that the snap is a success (symmetry-aware E < 0.3 units).
    method : the method name.
    template : the template name.
    features : the verification features (see :mod:`alignment.verify`).
    n_crop_points : scene points inside the crop box.
    hypotheses : how many starting poses were refined.
    fallback_used : whether the global FPFH + RANSAC fallback ran.
    seated : whether a template face was found resting on the removed plane and the pose held on it
        (:mod:`alignment.support`).
    cpu_s : CPU time of this process during the snap, seconds (all threads; a fairer speed measure than
        ``time_s`` on a shared machine).
    camera_source : where the camera came from: ``file`` (given), ``bop``, ``camerainfo``, ``estimated`` (from an
        organized grid) or ``none`` (:mod:`alignment.viewpoint`).
    view : ``camera``, ``virtual`` (a sensor position without a camera) or ``none`` (no viewpoint).
    sensor : the sensor model the snap used (:mod:`alignment.sensor`; ``auto`` resolved).
    hint_projected : the hint's rotation, as written, was off a rotation (within the pose tolerance) and was
        projected onto the nearest one (set by the caller that read it).
    """

    T_cam_obj: Transform
    fitness: float
    inlier_rmse: float
    iterations: int
    time_s: float
    trusted: bool
    confidence: float
    method: str
    template: str = ""
    features: dict[str, float] = field(default_factory=dict)
    n_crop_points: int = 0
    hypotheses: int = 1
    fallback_used: bool = False
    cpu_s: float = 0.0
    seated: bool = False
    camera_source: str = "none"
    view: str = "camera"
    sensor: str = "none"
    hint_projected: bool = False
    #: with ``SnapParams.record_stops``: ``(T_cam_obj, features)`` of the snap finished at each pose the stop rule
    #: asked about (calibration records; not in the JSON)
    stops: tuple[tuple[Transform, dict[str, float]], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """The ``ugm align`` JSON."""
        return {
            "T_cam_obj": self.T_cam_obj.to_dict("cam", "obj"),
            "fitness": self.fitness,
            "inlier_rmse": self.inlier_rmse,
            "iterations": self.iterations,
            "time_s": self.time_s,
            "trusted": self.trusted,
            "confidence": self.confidence,
            "method": self.method,
            "template": self.template,
            "features": dict(self.features),
            "n_crop_points": self.n_crop_points,
            "hypotheses": self.hypotheses,
            "fallback_used": self.fallback_used,
            "seated": self.seated,
            "cpu_s": self.cpu_s,
            "camera_source": self.camera_source,
            "view": self.view,
            "sensor": self.sensor,
            "hint_projected": self.hint_projected,
        }


def as_hint(T: Transform | np.ndarray | Sequence) -> Transform:
    """The hint as a :class:`Transform`; a 4x4 array is checked (NaN, non-rigid) and named in the error."""
    if isinstance(T, Transform):
        return T
    try:
        return Transform.from_matrix(np.asarray(T, dtype=float))
    except (TransformError, ValueError, TypeError) as e:
        raise HintError(f"hint T_cam_obj is not a rigid transform: {e}") from None


def scene_tree(points: np.ndarray):
    """A ``scipy.spatial.cKDTree`` over scene points, built for one snap's queries: unbalanced, without compacted
    nodes. Its nearest neighbours are the exact ones; it moved 5 of seed 0's 300 snaps by at most 2e-13 cm against
    the balanced tree's (rounding), and it builds in half the time (a door's 8 10^4 fine voxels: 19 ms against
    37 ms) and answers the stages' queries as fast or faster (2.5 against 2.9 ms per 2000)."""
    from scipy.spatial import cKDTree

    return cKDTree(points, balanced_tree=False, compact_nodes=False)


# ------------------------------------------------------------------------------ the shared context
class _Context:
    """Everything one snap reuses: the prepared scene, its KD-trees and depth image, the renderer.

    ``camera`` is the pinhole camera of the view frame (:mod:`alignment.viewpoint`), None without a viewpoint:
    then nothing here casts rays or reads pixels (the visible template is the whole outer surface, the stages pair
    scene points with it, and the view-aware features are NaN). ``sensor`` the sensor model
    (:mod:`alignment.sensor`)."""

    def __init__(
        self,
        prep: Prepared,
        renderer: Renderer | None,
        camera: Camera | None,
        params: SnapParams,
        template: Template,
        sensor: SensorModel,
        range_m: float,
    ):
        self.prep = prep
        self.renderer = renderer
        self.template = template
        self.sensor = sensor
        # the sensor's noise at the hint's range widens the tolerances it would break (a LiDAR's centimetre)
        sig = float(sensor.sigma_z(range_m)) if range_m > 0 else 0.0
        params = dataclasses.replace(
            params, inlier_m=max(params.inlier_m, 3.0 * sig), depth_tol_m=max(params.depth_tol_m, 5.0 * sig)
        )
        self.params = params
        self.radius = template.radius_m
        self.trust: TrustModel | None = None  # the snap's trust model: the search stops at a pose it trusts
        self.hint: Transform | None = None  # the operator's hint (view frame): the verification's hint prior
        self.group: list[Transform] = []  # the template's symmetry group (geometry.symmetry_group)
        self.stops: list[tuple[Transform, Features]] | None = [] if params.record_stops else None
        v = template.vertices
        self.box = (v.min(axis=0), v.max(axis=0))
        self.tree = scene_tree(prep.points)
        self.intrinsics = camera
        keep = prep.off_plane(prep.crop, params.plane_distance_m) if prep.plane is not None else None
        self.depth = self.scene_xyz = None
        if camera is not None:
            # the crop as one point per pixel (the nearest; alignment.kernels.pixel_images): its depth for the
            # free-space check, and (plane-free) for the verification's per-pixel residuals
            from .kernels import pixel_images

            K = camera
            depth, self.scene_xyz = pixel_images(
                prep.crop,
                np.ones(len(prep.crop), dtype=bool) if keep is None else keep,
                float(K.fx),
                float(K.fy),
                float(K.cx),
                float(K.cy),
                int(K.width),
                int(K.height),
            )
            self.depth = depth.reshape(K.height, K.width)
        # the plane-free crop at the two fine resolutions, once: stages cut balls around their pose from these
        off = prep.crop if keep is None else prep.crop[keep]
        self.raw_cloud = off  # the plane-free crop, every measured point
        self._region: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (centre, fine, model) voxels
        self._fine_cache: tuple[np.ndarray, np.ndarray, Any] | None = None
        # where it pays, once the search leaves its first region: the whole crop in both voxel sizes and a tree
        # over its fine voxels, built once (voxels_near, fine_target)
        self._crop_voxels: tuple[np.ndarray, np.ndarray] | None = None
        self._crop_fine_tree = None
        self._first_ball_share = 0.0  # the share of the crop's points in the first region's ball
        self._occ: dict[float, tuple] = {}
        self._features: dict[bytes, Features] = {}
        self._all_sides: View | None = None
        self._coarse_nearest = None
        self.iterations = 0
        self.pre_exact: Transform | None = None  # the pose exact_refine started from
        self.support_normal: np.ndarray | None = None  # set by seat(): the plane the pose rests on (camera frame)

    @property
    def viewless(self) -> bool:
        return self.renderer is None

    @property
    def coarse_nearest(self):
        """Nearest coarse-target points through a lazily filled 8 mm grid (:class:`alignment.surface.NearestGrid`,
        the same answers as the k-d tree up to the target's own voxel size): the coarse stages ask about the same
        cells iteration after iteration, and a look-up is a gather where a k-d query in a dense crop costs
        milliseconds."""
        if self._coarse_nearest is None:
            from .surface import NearestGrid

            reach = max((c for c, _ in self.params.coarse_stages), default=0.08) + 0.01
            self._coarse_nearest = NearestGrid(self.prep.points, self.tree, cell_m=self.params.voxel_m, reach_m=reach)
        return self._coarse_nearest

    def occupancy_grid(self, cell_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The crop's 3-D occupancy grid (``cell_m`` cells, a cell of slack for rotation error) for
        :func:`translation_peaks`, once per snap: (grid origin (3,), grid shape (3,), the grid float32)."""
        hit = self._occ.get(cell_m)
        if hit is None:
            from scipy.ndimage import maximum_filter

            sc = self.prep.points
            lo = sc.min(axis=0) - 0.1
            shape = np.ceil((sc.max(axis=0) + 0.1 - lo) / cell_m).astype(int) + 1
            grid = np.zeros(shape, dtype=np.float32)
            idx = np.floor((sc - lo) / cell_m).astype(int)
            grid[idx[:, 0], idx[:, 1], idx[:, 2]] = 1.0
            grid = maximum_filter(grid, size=2)
            hit = self._occ[cell_m] = (lo, shape, grid)
        return hit

    def view(self, T: Transform, fine: bool = False) -> View:
        """The template as the camera would see it at ``T`` (without a viewpoint: its whole outer surface)."""
        if self.renderer is None:
            return self.all_sides()
        return self.renderer.view(T, target_points=self.params.fine_points if fine else self.params.coarse_points)

    def all_sides(self) -> View:
        """The template's outer surface, evenly thinned to ``fine_points``, as a View without pixels: what stands in
        for the visible template where there is no viewpoint."""
        if self._all_sides is None:
            surf = self.surface
            step = max(1, len(surf.points) // max(self.params.fine_points, 1))
            pts, nrm = surf.points[::step], surf.normals[::step]
            z = np.zeros(0)
            self._all_sides = View(pts, nrm, np.zeros((0, 2), dtype=np.int64), z, 0, 1)
        return self._all_sides

    def features(self, T: Transform) -> Features:
        """The verification features of pose ``T`` (memoised per pose: the search, the polish and the final
        verdict ask about the same pose)."""
        key = T.as_matrix().tobytes()
        hit = self._features.get(key)
        if hit is None:
            hit = self._features[key] = self._compute_features(T)
        return hit

    def _compute_features(self, T: Transform) -> Features:
        if self.viewless:
            from .verify import compute_viewless_features

            return compute_viewless_features(
                self.all_sides(), T, self.tree, self.prep.points, inlier_m=self.params.inlier_m, box=self.box
            )
        return compute_features(
            self.view(T, fine=True),
            T,
            self.tree,
            self.depth,
            self.scene_xyz,
            self.intrinsics,
            inlier_m=self.params.inlier_m,
            depth_tol_m=self.params.depth_tol_m,
            scene_points=self.prep.points,
            box=self.box,
            window_px=self.params.free_space_window_px,
            occlusion_aware=self.params.occlusion_aware,
        )

    def _near(self, cloud: np.ndarray, T: Transform, margin_m: float) -> np.ndarray:
        """The points of ``cloud`` within the template radius + ``margin_m`` of the pose's origin."""
        d = cloud - T.translation
        r = self.radius + margin_m
        return cloud[np.einsum("ij,ij->i", d, d) <= r * r]

    _REGION_SLACK_M = 0.05  # a region serves the poses this close to its centre

    def voxels_near(self, T: Transform) -> tuple[np.ndarray, np.ndarray]:
        """(fine (F, 3), model (M, 3)): the plane-free crop in ``fine_voxel_m`` and ``model_voxel_m`` voxels, over
        a ball around the pose wide enough for every stage asked about a pose within 5 cm of it (its radius + 6 cm
        of the fine stages + the slack + two voxel diagonals).

        Each region voxelises its ball alone, so a snap never pays for the rest of a large crop (a cluttered table
        in a real frame, 10^5 points, around a 10 cm object). Where the ball holds most of the crop
        (:meth:`_whole_crop_pays`: a door's holds all of it, 1.6 10^5 points, 40 ms to voxelise at the two
        sizes), the whole crop is voxelised once and every later region is cut from it instead of paying that
        again per hypothesis. Both give the same voxels within every stage's reach: a voxel's points are summed
        in the crop's order either way, and the voxels the ball cuts lie two voxel diagonals beyond that reach."""
        c = self._region
        if c is not None and np.linalg.norm(c[0] - T.translation) <= self._REGION_SLACK_M:
            return c[1], c[2]
        p = self.params
        diag = math.sqrt(3.0) * max(p.fine_voxel_m, p.model_voxel_m)
        margin = 0.06 + self._REGION_SLACK_M + 2.0 * diag
        if c is not None and self._whole_crop_pays():
            whole = self.crop_voxels()
            fine, model = self._near(whole[0], T, margin), self._near(whole[1], T, margin)
        else:
            raw = self._near(self.raw_cloud, T, margin)
            if c is None:
                self._first_ball_share = len(raw) / max(len(self.raw_cloud), 1)
            fine, model = voxel_downsample(raw, p.fine_voxel_m), voxel_downsample(raw, p.model_voxel_m)
        self._region = (T.translation.copy(), fine, model)
        return fine, model

    def _whole_crop_pays(self) -> bool:
        """Whether a search leaving its first region should work on the whole crop (voxels, the fine tree): when
        the first region's ball held at least half the crop's points, the whole crop costs at most two balls and
        the hypotheses of a spread search ask for more. Around a small object in a large cluttered crop (a real
        frame) the ball holds a tenth of it, and balls stay cheaper."""
        return self._first_ball_share >= 0.5

    def crop_voxels(self) -> tuple[np.ndarray, np.ndarray]:
        """(fine, model): the whole plane-free crop in ``fine_voxel_m`` and ``model_voxel_m`` voxels, once."""
        if self._crop_voxels is None:
            p = self.params
            self._crop_voxels = (
                voxel_downsample(self.raw_cloud, p.fine_voxel_m),
                voxel_downsample(self.raw_cloud, p.model_voxel_m),
            )
        return self._crop_voxels

    def fine_target(self, T: Transform):
        """(points (F, 3), cKDTree): the crop without the plane, in ``fine_voxel_m`` voxels, for the fine stages at
        pose ``T``. They pair within their distance of the template, i.e. within the template radius + that
        distance of the pose: a target is the ball holding those points for every pose up to 4 cm away (reused
        there with its tree). Where the whole crop pays (:meth:`_whole_crop_pays`), a search that has moved on
        gets the whole crop's fine voxels with one tree for the rest of the snap (a door's ball holds 8 10^4 fine
        voxels, the whole crop's). The nearest neighbours within reach, hence the pairs, are the same either way."""
        reuse = 0.04
        c = self._fine_cache
        if c is not None and np.linalg.norm(c[0] - T.translation) <= reuse:
            return c[1], c[2]
        if c is not None and self._whole_crop_pays():
            if self._crop_fine_tree is None:
                pts = self.crop_voxels()[0]
                if len(pts) < 6:
                    return self.prep.points, self.tree
                self._crop_fine_tree = (pts, scene_tree(pts))
            return self._crop_fine_tree
        pair = max((corr for corr, _ in self.params.fine_stages), default=0.02)
        pts = self._near(self.voxels_near(T)[0], T, pair + reuse)
        if len(pts) < 6:
            return self.prep.points, self.tree
        tree = scene_tree(pts)
        self._fine_cache = (T.translation.copy(), pts, tree)
        return pts, tree

    def _stages(self, T: Transform, stages, fine: bool, translation_first: bool = False) -> Transform:
        """Template-to-scene robust point-to-plane stages, re-casting the visible template at every stage:
        on the whole (plane-free, coarse) crop, or (``fine``) on the full-resolution points near the pose; with
        ``translation_first`` the first stage only moves the template."""
        from .icp import normal_space_weights, point_to_plane_icp

        if self.viewless:  # no visible side to pair from the template: the scene's points pair with its surface
            return self.model_stages(T, stages)
        target = None
        for k, (corr, iters) in enumerate(stages):
            if target is None:
                target = self.fine_target(T) if fine else (self.prep.points, self.coarse_nearest)
            v = self.view(T, fine=fine)
            pts, nrm = v.points_obj, v.normals_obj
            if self.params.occlusion_aware and len(pts):
                # a template point behind something the camera saw in front of it is hidden: paired, it would pull
                # the pose onto the occluder (an object half behind another). A pose far behind the object sees
                # almost all of its points "hidden" by the object itself; then they all stay (they pull it forward)
                D = self.depth[v.pixels[:, 1], v.pixels[:, 0]]
                seen = ~((D > 0) & (D < v.depth_m - self.params.depth_tol_m))
                if seen.sum() >= max(6, self.params.occlusion_min_seen * len(seen)):
                    pts, nrm = pts[seen], nrm[seen]
            if len(pts) < 6:
                break
            w = normal_space_weights(nrm, self.params.normal_balance) if self.params.normal_balance else None
            out = point_to_plane_icp(
                pts,
                nrm,
                target[1],
                target[0],
                T,
                max_corr_m=corr,
                kernel_m=corr,
                max_iterations=iters,
                weights=w,
                point_weight=self.params.point_weight,
                translation_only=translation_first and k == 0,
            )
            self.iterations += out.iterations
            T = out.T_cam_obj
        return T

    def model_target(self, T: Transform, max_points: int | None = None) -> np.ndarray:
        """(S, 3) scene points for the scene-to-model stages: the crop within the template radius + 2 cm of the
        pose, plane removed, ``model_voxel_m`` voxels, thinned evenly to ``max_points`` (default
        ``model_max_points``)."""
        return self._thinned_near(self.voxels_near(T)[1], T, max_points or self.params.model_max_points)

    def _thinned_near(self, cloud: np.ndarray, T: Transform, n: int) -> np.ndarray:
        """The points of ``cloud`` within the template radius + 2 cm of pose ``T``, thinned evenly to at most
        ``n``."""
        pts = self._near(cloud, T, 0.02)
        if len(pts) > n:
            pts = pts[:: int(np.ceil(len(pts) / n))]
        return pts

    @property
    def surface(self):
        """The template's outer surface (:func:`alignment.surface.outer_surface`, cached per shape and spacing)."""
        from .surface import outer_surface

        return outer_surface(self.template, spacing_m=self.params.surface_spacing_m)

    def seat(self, T: Transform, template: Template) -> Transform:
        """``T`` seated on the removed plane when a template face rests on it (:mod:`alignment.support`), then
        refined by the scene-to-model stages within the plane; from here on every scene-to-model stage keeps it
        there. ``T`` unchanged when no face rests on the plane, when holding it there raises the fit's robust
        cost by more than ``support_max_cost_rise`` (:func:`alignment.icp.scene_to_model_cost_rise`), or when
        ``support_contact`` is off."""
        from .support import find_contact, oriented_plane, seat, support_patches

        p = self.params
        # a point-cloud model's hull is the hull of the points seen, not of the object: no contact face there
        if not p.support_contact or self.prep.plane is None or not p.model_stages or template.mesh is None:
            return T
        plane = oriented_plane(self.prep.plane)
        contact = find_contact(
            support_patches(template), T, plane, max_gap_m=p.support_max_gap_m, max_tilt_deg=p.support_max_tilt_deg
        )
        if contact is None:
            return T
        T_s = self.model_stages(seat(T, contact, plane), p.support_stages, support_normal=plane[:3])
        # the data must agree: seated, the fit may cost only what 3 fewer degrees of freedom cost under noise (an
        # object knocked off its support, or hovering above it, fits far worse held on the plane)
        from .icp import scene_to_model_cost_rise

        surf = self.surface
        rise = scene_to_model_cost_rise(self.model_target(T), surf, T, T_s, kernel_m=p.model_stages[-1][0])
        if not rise <= p.support_max_cost_rise:
            return T
        self.support_normal = plane[:3]
        return T_s

    def model_stages(
        self, T: Transform, stages, max_points: int | None = None, support_normal: np.ndarray | None = None
    ) -> Transform:
        """Scene-to-model point-to-plane stages against the template's outer surface (:mod:`alignment.surface`)
        on at most ``max_points`` scene points; by default ``model_max_points``, and ``model_final_points`` for
        the last stage (more points average the sensor's depth steps down: from the true pose, 7 of 25 benchmark
        near misses end under the criterion with 8000 points in the last stage against 3 with 4000)."""
        from .icp import scene_to_model_icp

        surf = self.surface
        for k, (corr, iters) in enumerate(stages):
            last = max_points is None and k == len(stages) - 1
            pts = self.model_target(T, self.params.model_final_points if last else max_points)
            if len(pts) < 10:
                break
            out = scene_to_model_icp(
                pts,
                surf,
                T,
                max_corr_m=corr,
                kernel_m=corr,
                max_iterations=iters,
                support_normal=self.support_normal if support_normal is None else support_normal,
            )
            self.iterations += out.iterations
            T = out.T_cam_obj
        return T

    def exact_refine(self, T: Transform) -> Transform:
        """``exact_iters`` scene-to-model iterations with exact closest-point pairs (kernel: the last model
        stage's) on at most ``exact_points`` scene points; ``T`` unchanged for point-cloud templates."""
        from .icp import scene_to_model_icp

        surf = self.surface
        self.pre_exact = T
        if surf.closest is None or self.params.exact_iters <= 0 or not self.params.model_stages:
            return T
        p = self.params
        cloud = self.raw_cloud if p.exact_raw else self.voxels_near(T)[1]
        if p.exact_leverage_share > 0:
            from .icp import informative_subset

            # candidates paired within twice the kernel: the coarse grid's sample (the one nearest to its 6 mm
            # cell's centre) can lie farther than the nearest
            pts = informative_subset(
                self._near(cloud, T, 0.02),
                surf,
                T,
                p.exact_points,
                max_dist_m=2 * p.model_stages[-1][0],
                support_normal=self.support_normal,
                share=p.exact_leverage_share,
            )
        else:
            pts = self._thinned_near(cloud, T, p.exact_points)
        if len(pts) < 10:
            return T
        kernel = p.model_stages[-1][0]
        # the sensor's expected quantised depth and the occlusion rays both look from the camera: not without one
        quant = self.sensor if (p.exact_quantization and self.sensor.quantized and not self.viewless) else None
        out = scene_to_model_icp(
            pts,
            surf,
            T,
            max_corr_m=kernel,
            kernel_m=kernel,
            max_iterations=p.exact_iters,
            closest=surf.closest,
            closest_occlusion=p.exact_occlusion and not self.viewless,
            quantization=quant,
            focal_px=self.intrinsics.fx if self.intrinsics is not None else 525.0,
            support_normal=self.support_normal,
        )
        self.iterations += out.iterations
        return out.T_cam_obj

    def pose_sd(self, T: Transform) -> float:
        """The pose's standard deviation along its weakest direction (E units), see
        :func:`alignment.icp.scene_to_model_pose_sd`."""
        from .icp import scene_to_model_pose_sd

        surf = self.surface
        kernel = self.params.model_stages[-1][0] if self.params.model_stages else self.params.inlier_m
        return scene_to_model_pose_sd(
            self.model_target(T), surf, T, kernel_m=kernel, support_normal=self.support_normal
        )

    def refine(self, T: Transform, model: bool = True, local: bool = False) -> Transform:
        """Coarse-to-fine: template-to-scene stages with the visible template on the whole (plane-free) crop,
        then on the full-resolution points near the pose, then (``model``) scene-to-model stages for the last
        millimetres. Without a viewpoint: scene-to-model stages only (``viewless_stages``, then ``model``)."""
        if self.viewless:
            T = self.model_stages(T, self.params.viewless_stages)
            return self.model_stages(T, self.params.model_stages) if model else T
        stages = self.params.coarse_stages
        if local:
            cap = self.params.local_corr_share * self.template.radius_m
            stages = tuple((min(c, cap), n) for c, n in stages)
        T = self._stages(T, stages, False, self.params.coarse_translation_first)
        T = self._stages(T, self.params.fine_stages, True)
        return self.model_stages(T, self.params.model_stages) if model else T


@cached(LRUCache(maxsize=32), key=geometry_key, lock=threading.Lock())
def _renderer(template: Template, intrinsics: Camera, target_points: int) -> Renderer:
    """Renderers are cached per (template geometry, camera, target points): building the ray-casting scene costs
    a few ms. The renderer's ``template`` is the first one of that shape it was built for; the snap reads only
    its geometry."""
    return Renderer(template, intrinsics, target_points=target_points)


# ------------------------------------------------------------------------------ snap
# Over 80 lines by its signature and docstring (the public entry point's keyword arguments, each documented);
# the body is a sequence of named steps.
def snap(
    cloud: Cloud | np.ndarray,
    template: Template | str,
    T_cam_obj_hint: Transform | np.ndarray,
    *,
    method: Method = "default",
    camera: Camera | None = None,
    sensor: str | SensorModel = "auto",
    T_frame_sensor: Transform | None = None,
    params: SnapParams | None = None,
    trust: TrustModel | None = None,
    seed: int = 0,
) -> AlignmentResult:
    """Snap ``template`` onto ``cloud`` starting from the operator's hint.

    Parameters
    ----------
    cloud : the scene: a :class:`datasets.Cloud` in any frame, or an (N, 3) float64 array (camera frame ``cam``,
        metres).
    template : a :class:`Template` or a name / file for :func:`get_template`.
    T_cam_obj_hint : the operator's rough pose of the template in the cloud's frame, ``T_<frame>_obj``
        (Transform or 4x4 array); the result's ``T_cam_obj`` is in the same frame.
    method : ``"default"``, ``"baseline"`` or ``"kiss"`` (see the module docstring).
    camera : the camera that took the cloud (default: the cloud's own, else estimated from an organized grid, else
        none; :func:`alignment.viewpoint.resolve_view`); an organized cloud must fit it (``CameraError``).
    sensor : ``auto``, ``kinect``, ``depth``, ``lidar``, ``none`` or a :class:`alignment.sensor.SensorModel`.
    T_frame_sensor : the sensor's pose in the cloud's frame; default: the origin when the cloud is in its camera's
        frame (frame ``cam``, or a camera known), else unknown (no viewpoint).
    params : tuning (:class:`SnapParams`); trust : the trust model (default: the shipped calibration).
    seed : seeds every random draw (template sampling, RANSAC).

    Raises
    ------
    HintError : the hint is not a finite rigid transform, or lies behind the camera.
    ObjectNotInViewError : the crop around the hint holds too few points.
    TemplateError : the template cannot be found or read.
    AlignmentError : an unknown method or sensor, or an empty / malformed cloud.
    datasets.camera.CameraError : the camera does not match the organized cloud's grid.
    """
    t0 = time.perf_counter()
    c0 = time.process_time()
    if method not in METHODS:
        raise AlignmentError(f"unknown alignment method {method!r}; choose one of {', '.join(METHODS)}")
    params = params or SnapParams()
    hint_F = as_hint(T_cam_obj_hint)
    if not isinstance(template, Template):
        template = get_template(template)
    if not isinstance(sensor, SensorModel) and sensor != "auto":
        sensor = sensor_model(sensor)  # an unknown name fails before any work
    view, crop_V, hint, T_F_V, K, z_sensor = _view_and_crop(cloud, camera, T_frame_sensor, hint_F, template, params)
    sensor = _auto_sensor(view, z_sensor) if not isinstance(sensor, SensorModel) else sensor
    prep = _prepare(crop_V, hint, template, params, seed)
    renderer = None if K is None else _renderer(template, K, params.coarse_points)
    rng_m = float(np.linalg.norm(hint.translation)) if view.kind != "none" else 0.0
    ctx = _Context(prep, renderer, K, params, template, sensor, rng_m)
    model = trust or load_trust_model()
    ctx.trust = model
    ctx.hint = hint
    ctx.group = _symmetry_group(template)
    T, n_hyp, fallback = _register(ctx, template, hint, method, seed)
    f = _verify(ctx, T)
    conf = 0.0 if ctx.viewless else model.confidence(f)
    T_out = T if T_F_V is None else T_F_V @ T
    stops = tuple(((S if T_F_V is None else T_F_V @ S), g.to_dict()) for S, g in (ctx.stops or ()))
    return AlignmentResult(
        T_cam_obj=T_out,
        fitness=f.fitness,
        inlier_rmse=f.inlier_rmse,
        iterations=ctx.iterations,
        time_s=time.perf_counter() - t0,
        cpu_s=time.process_time() - c0,
        trusted=bool(conf >= model.threshold) and not ctx.viewless,
        confidence=conf,
        method=method,
        template=template.name,
        features=f.to_dict(),
        n_crop_points=len(prep.crop),
        hypotheses=n_hyp,
        fallback_used=fallback,
        seated=ctx.support_normal is not None,
        camera_source=view.camera_source,
        view=view.kind,
        sensor=sensor.name,
        stops=stops,
    )


def _view_and_crop(cloud, camera, T_frame_sensor, hint_F: Transform, template: Template, params: SnapParams):
    """The view (:func:`alignment.viewpoint.resolve_view`), the crop around the hint and the hint in the view
    frame ``V``, ``T_F_V`` (None: ``V`` is the cloud's frame), the camera ``K`` the snap looks through (None
    without a viewpoint) and the crop's depths along the sensor's axis (None without a camera)."""
    from .viewpoint import resolve_view

    pts = _scene_points(cloud)
    view = resolve_view(cloud, camera=camera, T_frame_sensor=T_frame_sensor)
    if view.kind == "camera":
        z = (view.T_frame_sensor.inverse() @ hint_F).translation[2]
        if z <= 0:
            raise HintError(f"hint places the template behind the camera (z = {z:.3f} m)")
    crop_F = _crop(pts, hint_F, template, params)
    T_F_V, K, z_sensor = _view_frame(view, crop_F, hint_F)
    crop_V = crop_F if T_F_V is None else T_F_V.inverse().apply(crop_F)
    hint = hint_F if T_F_V is None else T_F_V.inverse() @ hint_F
    return view, crop_V, hint, T_F_V, K, z_sensor


def _auto_sensor(view, z_sensor: np.ndarray | None) -> SensorModel:
    """``sensor="auto"``: Kinect when the crop's depths sit on its disparity steps, else by the kind of view."""
    if z_sensor is not None and detect_kinect_steps(z_sensor):
        return sensor_model("kinect")
    return sensor_model({"camera": "depth", "virtual": "lidar", "none": "none"}[view.kind])


def _scene_points(cloud: Cloud | np.ndarray) -> np.ndarray:
    """The scene as (N, 3) float64 points, checked: a bad shape or no finite point is an error naming it."""
    pts = cloud.points if isinstance(cloud, Cloud) else np.asarray(cloud, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise AlignmentError(f"cloud points must have shape (N, 3), got {pts.shape}")
    if len(pts) == 0 or not np.isfinite(pts).any():
        raise AlignmentError("the cloud has no finite points")
    # non-finite points need no filtering here: the crop's comparisons are False for NaN, so they never enter it
    return pts


def _crop(pts: np.ndarray, hint: Transform, template: Template, params: SnapParams) -> np.ndarray:
    """The points inside the crop box around the hint (the cloud's frame): the one pass over the whole cloud."""
    from .preprocess import crop_box

    half = template.radius_m + params.crop_margin_m
    crop = pts[crop_box(pts, hint, half)]
    if len(crop) < params.min_crop_points:
        raise ObjectNotInViewError(
            f"object not in view of the hint: the crop around it holds {len(crop)} scene points "
            f"(need >= {params.min_crop_points}; crop half-size {half:.3f} m around "
            f"t = {np.round(hint.translation, 3).tolist()} m)"
        )
    return crop


def _view_frame(view, crop_F: np.ndarray, hint_F: Transform):
    """``(T_F_V or None, the view frame's pinhole camera or None, the crop's depths along the sensor's axis or
    None)`` for a :class:`alignment.viewpoint.View`: the camera's optical frame, a virtual camera's, or (no
    viewpoint) the cloud's own frame (None)."""
    from .viewpoint import virtual_camera

    if view.kind == "none":
        return None, None, None
    T_F_S = view.T_frame_sensor
    ident = T_F_S.angle == 0.0 and not np.any(T_F_S.translation)
    crop_S = crop_F if ident else T_F_S.inverse().apply(crop_F)
    if view.kind == "camera":
        return (None if ident else T_F_S), view.camera.pinhole(), crop_S[:, 2]
    K, T_S_V = virtual_camera(crop_S, T_F_S.inverse().apply(hint_F.translation))
    return T_F_S @ T_S_V, K, crop_S[:, 2]


def _prepare(pts: np.ndarray, hint: Transform, template: Template, params: SnapParams, seed: int) -> Prepared:
    """The crop (``pts``, already cut around the hint by :func:`_crop`), its dominant plane removed (unless the
    template keeps it), downsampled."""
    return prepare_scene(
        pts,
        hint,
        template_radius_m=template.radius_m,
        template_extents_m=template.extents_m,
        crop_margin_m=params.crop_margin_m,
        voxel_m=params.voxel_m,
        remove_plane=params.remove_plane and bool(template.params.get("remove_plane", True)),
        plane_distance_m=params.plane_distance_m,
        min_crop_points=params.min_crop_points,
        seed=seed,
        cropped=True,
    )


def _register(
    ctx: _Context, template: Template, hint: Transform, method: str, seed: int
) -> tuple[Transform, int, bool]:
    """The pose by ``method`` from the hint: (T_cam_obj, hypotheses refined, whether the global fallback ran).
    ``baseline`` and ``kiss`` register the full template (sampled with ``seed``) and refine one hypothesis."""
    if method == "default":
        return _default(ctx, template, hint, seed)
    params = ctx.params
    src = template.sample_points(params.baseline_points, np.random.default_rng(seed))
    if method == "baseline":
        from .icp import open3d_point_to_point

        out = open3d_point_to_point(
            src, ctx.prep.points, hint, max_corr_m=params.baseline_max_corr_m, max_iterations=params.baseline_iterations
        )
    else:
        from .icp import kiss_register

        out = kiss_register(
            src,
            ctx.prep.points,
            hint,
            voxel_m=params.voxel_m,
            max_corr_m=params.kiss_max_corr_m,
            kernel_m=params.kiss_max_corr_m / 3.0,
            max_iterations=params.kiss_iterations,
        )
    ctx.iterations = out.iterations
    return out.T_cam_obj, 1, False


def _symmetry_group(template: Template) -> list[Transform]:
    from geometry import symmetry_group

    return symmetry_group(template.symmetry)


def _verify(ctx: _Context, T: Transform) -> Features:
    """The verification features of pose ``T``, with its self-consistency: how far a short fine refinement still
    moves it (``drift``) and its weakest direction's standard deviation (``pose_sd``), and how far it lies from
    the hint in the hint's own uncertainty (``hint_shift``, ``hint_turn``: :func:`alignment.verify.hint_move`)."""
    f = ctx.features(T)
    # The drift refinement is verification only: its iterations are not the method's and its pose is not
    # returned. It starts from the pose before the exact iterations: a sample-paired refinement of the exactly
    # paired pose would only measure the pairing bias between the two (asked of that pose, the calibration set's
    # recall at 99.5 % precision is 0.73, not 0.83).
    T_v = ctx.pre_exact if ctx.pre_exact is not None else T
    it = ctx.iterations
    T_d = ctx.model_stages(T_v, ((0.005, 10),))
    ctx.iterations = it
    e_d = pose_error(T_d, T_v)
    p = ctx.params
    h_t, h_q = (0.0, 0.0) if ctx.hint is None else hint_move(T, ctx.hint, ctx.group, p.hint_sigma_m, p.hint_sigma_deg)
    return dataclasses.replace(f, drift=e_d.et_cm + e_d.eq_deg, pose_sd=ctx.pose_sd(T), hint_shift=h_t, hint_turn=h_q)


def _default(ctx: _Context, template: Template, hint: Transform, seed: int) -> tuple[Transform, int, bool]:
    """The ``default`` method: refine the hint; if its score is low, more hypotheses; FPFH + RANSAC last; then a
    local polish of the chosen pose."""
    T, n_hyp, fallback = _search(ctx, template, hint, seed)
    T, n_more = _finish(ctx, template, hint, T)
    return T, n_hyp + n_more, fallback


def _finish(ctx: _Context, template: Template, hint: Transform, T: Transform) -> tuple[Transform, int]:
    """The chosen pose's last steps: the local polish, the seat on its support and the exact iterations; returns
    the pose and the polish's extra hypotheses."""
    n_more = 0
    p = ctx.params
    flat = template.flat_share
    if p.polish and (p.polish_flat_share is None or flat is None or flat >= p.polish_flat_share):
        T, n_more = _polish(ctx, T, hint)
    return ctx.exact_refine(ctx.seat(T, template)), n_more


def _polish(ctx: _Context, T: Transform, hint: Transform) -> tuple[Transform, int]:
    """Local search around ``T``: ``T`` itself and the best ``polish_peaks`` translations within
    ``polish_max_shift_m`` by occupancy cross-correlation (2 cm cells), plus (``polish_turn_deg`` > 0) turns
    about the object's z axis, each refined (fine stage, light scene-to-model stages) and ranked by the
    verification score.

    Scene-to-model pairs reach about 1 cm: a door panel that ICP left 2-3 cm off along its face, held only by
    the handle and the edges, stays there; its score (0.91 against 0.99 at the truth) says so. Another fine
    stage from the pose itself slides it most of the way back (its template-to-scene pairs reach 2 cm); the
    translation search finds the rest. On 150 benchmark samples the second translation peak and the +-3 degree
    turns never won over these two (the turns tied with ``T`` itself), so they are off by default. Returns the
    best pose (after a full scene-to-model refinement if it moved) and how many candidates were refined."""
    p = ctx.params
    f0 = ctx.features(T)
    if f0.score >= p.polish_below_score:
        return T, 0
    # a peak within 1.5 cm of T is T itself at the 2 cm cells' resolution: refining it again repeats T's
    peaks = translation_peaks(ctx, T, n_peaks=p.polish_peaks, cell_m=0.02, max_shift_m=p.polish_max_shift_m)
    cands = [T] + [P for P in peaks if np.linalg.norm(P.translation - T.translation) > 0.015]
    a = math.radians(p.polish_turn_deg)
    if a > 0:
        for sgn in (1.0, -1.0):
            cands.append(T @ Transform.from_rotvec(np.array([0.0, 0.0, sgn * a])))
    best_T, best_s = T, f0.score
    for T0 in cands:
        T1 = ctx.model_stages(ctx._stages(T0, p.fine_stages, True), p.polish_stages, max_points=p.polish_points)
        if np.linalg.norm(T1.translation - hint.translation) > p.max_shift_from_hint_m:
            continue
        s1 = ctx.features(T1).score
        if s1 > best_s + 1e-3:
            best_T, best_s = T1, s1
    if best_T is not T:
        best_T = ctx.model_stages(best_T, p.model_stages)
    return best_T, len(cands)


def _search(ctx: _Context, template: Template, hint: Transform, seed: int) -> tuple[Transform, int, bool]:
    """Refine the hint; if its score is low, more hypotheses; FPFH + RANSAC last. Candidates farther from the
    hint than any plausible operator error (``max_shift_from_hint_m``, ``max_turn_from_hint_deg``,
    symmetry-aware) are not taken: a door panel laid flat on the wall beside the door fits well, but no operator
    placed it there."""
    p = ctx.params
    group = ctx.group or _symmetry_group(template)

    def plausible(T: Transform) -> bool:
        if np.linalg.norm(T.translation - hint.translation) > p.max_shift_from_hint_m:
            return False
        turn = min((hint @ S).inverse().__matmul__(T).angle for S in group)
        return math.degrees(turn) <= p.max_turn_from_hint_deg

    def good(f: Features) -> bool:  # free space is NaN without a viewpoint: nothing to refuse on
        return f.score >= p.accept_score and not f.free_space > p.accept_free_space

    def verified(T: Transform) -> bool:
        # the trust model vouches for the pose as it stands: in clutter a right pose often scores below
        # accept_score (the neighbours hide part of it), and the other hypotheses would only cost time
        if ctx.stops is not None and not ctx.viewless:
            ctx.stops.append(_finished_at(ctx, template, hint, T))
        if not p.stop_when_trusted or ctx.trust is None or ctx.viewless:
            return False
        # stopping forgoes the other hypotheses, so it asks for more than trusting a final pose does: the stop
        # threshold is fitted on the poses where searches stopped (TrustModel.stop_threshold)
        return ctx.trust.confidence(_verify(ctx, T)) >= ctx.trust.stop_threshold

    best_T = ctx.refine(hint)
    best_f = ctx.features(best_T)
    if not plausible(best_T):
        best_f = Features(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0, p.inlier_m)  # any plausible candidate beats it
    n_hyp = 1
    if good(best_f) or (best_f.score > 0 and verified(best_T)):
        return best_T, n_hyp, False
    for T0 in _hypotheses(ctx, template, hint):
        n_hyp += 1
        # template-to-scene stages first; the scene-to-model stages (the last millimetres) only for a
        # candidate that already scores above the best so far
        T = ctx.refine(T0, model=False, local=True)
        f = ctx.features(T)
        if f.score <= best_f.score or not plausible(T):
            continue
        T = ctx.model_stages(T, p.model_stages)
        f = ctx.features(T)
        if f.score > best_f.score and plausible(T):
            best_T, best_f = T, f
            if good(best_f) or verified(best_T):
                return best_T, n_hyp, False
    fallback = False
    if best_f.score < p.fallback_score:
        from .icp import fpfh_ransac
        from .preprocess import estimate_normals

        fallback = True
        v = ctx.view(hint)
        if len(v.points_obj) >= 20:
            T_g = fpfh_ransac(
                v.points_obj,
                v.normals_obj,
                ctx.prep.points,
                estimate_normals(ctx.prep.points, radius_m=3.0 * p.voxel_m),
                voxel_m=p.voxel_m,
                seed=seed,
            )
            if T_g is not None:
                n_hyp += 1
                T = ctx.refine(T_g)
                f = ctx.features(T)
                if f.score > best_f.score and plausible(T):
                    best_T, best_f = T, f
    return best_T, n_hyp, fallback


def _finished_at(ctx: _Context, template: Template, hint: Transform, T: Transform) -> tuple[Transform, Features]:
    """The pose and features the snap returns when its search stops at ``T`` (:func:`_default`'s polish, seat and
    exact iterations, then :func:`_verify`), with the context's state (iterations, seat, the exact iterations'
    start) left as it was, so the search goes on unchanged."""
    saved = (ctx.iterations, ctx.pre_exact, ctx.support_normal)
    try:
        T1 = _finish(ctx, template, hint, T)[0]
        return T1, _verify(ctx, T1)
    finally:
        ctx.iterations, ctx.pre_exact, ctx.support_normal = saved


def _hypotheses(ctx: _Context, template: Template, hint: Transform) -> list[Transform]:
    """Extra starting poses, best first: for each of a few rotations (the hint's; turns of +-1/4 symmetry period
    about the symmetry axis; +-``rotation_step_deg`` about the object's axes), the best translations by 3-D
    cross-correlation of occupancy grids (covers large translation errors); all candidates ranked by their
    correlation (share of the visible template's cells that land on scene cells) times the hint's prior on
    their shift (``hint_sigma_m``) and turn (``hint_sigma_deg``), at most ``max_hypotheses``."""
    p = ctx.params
    axis = np.array(template.symmetry[0].axis, dtype=float) if template.symmetry else np.array([0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    order = template.symmetry[0].order if template.symmetry else 1
    half = math.pi / order  # halfway to the next symmetric copy: the worst place to start
    turns = [np.zeros(3), axis * half * 0.5, -axis * half * 0.5]
    step = math.radians(p.rotation_step_deg)
    for k in range(3):
        for sgn in (1.0, -1.0):
            turns.append(np.eye(3)[k] * sgn * step)
    cands: list[tuple[float, int, Transform]] = []
    far: list[Transform] = []  # the hint rotation's best overlay without the prior (translation_peaks fills it)
    for j, w in enumerate(turns):
        R0 = hint @ Transform.from_rotvec(w) if np.any(w) else hint
        # the turn's prior: its angle from the hint (a turn about the symmetry axis by a quarter period is that far
        # from the nearest symmetric copy too)
        turn_deg = math.degrees(float(np.linalg.norm(w)))
        w_rot = math.exp(-0.5 * (turn_deg / p.hint_sigma_deg) ** 2) if p.hint_sigma_deg > 0 else 1.0
        for T, c in translation_peaks(
            ctx,
            R0,
            n_peaks=p.n_translation_peaks,
            with_scores=True,
            prior_sigma_m=p.hint_sigma_m,
            unweighted_best=far if j == 0 else None,
        ):
            cands.append((c * w_rot, j, T))
    cands.sort(key=lambda x: (-x[0], x[1]))
    out = [T for _, _, T in cands[: p.max_hypotheses]]
    if p.hint_sigma_m > 0 and out:
        # the hint's rotation at its best overlay whatever its distance keeps the last place: a hint far off on an
        # uncluttered scene has no nearer candidate that is right
        if far and min(np.linalg.norm(far[0].translation - T.translation) for T in out) > 0.05:
            out = out[: p.max_hypotheses - 1] + far
    return out


def translation_peaks(
    ctx: _Context,
    T: Transform,
    *,
    n_peaks: int,
    cell_m: float = 0.02,
    max_shift_m: float | None = None,
    with_scores: bool = False,
    prior_sigma_m: float = 0.0,
    unweighted_best: list | None = None,
) -> list:
    """Up to ``n_peaks`` translations of pose ``T`` (rotation kept) that best overlay the visible template on the
    scene, by cross-correlation of 3-D occupancy grids (``cell_m`` cells) over the shifts within ``max_shift_m``:
    direct over a small shift box, by FFT of the grid block those shifts reach otherwise. With
    ``with_scores``, ``(pose, share of the template's cells on scene cells)`` pairs. With ``prior_sigma_m`` > 0
    the shares are weighted by ``exp(-d^2 / (2 prior_sigma_m^2))``, ``d`` the shift from ``T`` (the hint's
    uncertainty), before the peaks are picked, and the weighted shares are returned; ``unweighted_best`` (a list)
    then gets the pose of the best unweighted share appended."""
    v = ctx.view(T)
    if len(v.points_obj) < 10:
        return []
    max_shift_m = ctx.params.crop_margin_m if max_shift_m is None else max_shift_m
    m = T.apply(v.points_obj)  # visible template in the camera frame
    lo, shape, grid = ctx.occupancy_grid(cell_m)
    c = m.mean(axis=0)
    mi = np.floor((m - c) / cell_m).astype(int)
    mi -= mi.min(axis=0)
    off = (mi.mean(axis=0) + 0.5) * cell_m  # template centroid inside the kernel
    # the shifts to score: cells whose pose lies within max_shift_m of the current one (farther than any guess
    # error the crop was sized for)
    a = np.floor((c - max_shift_m - lo - off) / cell_m).astype(int)
    b = np.ceil((c + max_shift_m - lo - off) / cell_m).astype(int) + 1
    a, b = np.clip(a, 0, shape), np.clip(b, 0, shape)
    if np.any(b <= a):
        return []
    occ = np.unique(mi, axis=0)  # occupied kernel cells
    sub = _shift_correlation(grid, shape, a, b, mi, occ)
    pos_of = lambda ijk: lo + ijk * cell_m + off  # noqa: E731
    ijk = np.stack(np.unravel_index(np.arange(sub.size), sub.shape), axis=1) + a
    vals = sub.ravel()
    inside = np.linalg.norm(pos_of(ijk) - c, axis=1) <= max_shift_m
    ijk, vals = ijk[inside], vals[inside]
    if prior_sigma_m > 0:
        if unweighted_best is not None and len(vals):
            # best first, ties to the lower cell index, as below
            k0 = np.lexsort((np.ravel_multi_index(ijk.T, tuple(shape)), -vals))[0]
            unweighted_best.append(Transform(T.rotation, T.translation + (pos_of(ijk[k0]) - c)))
        d2 = np.sum((pos_of(ijk) - c) ** 2, axis=1)
        vals = vals * np.exp(-0.5 * d2 / prior_sigma_m**2)
    # best correlation first; ties (counts are whole numbers) to the lower cell index
    order = np.lexsort((np.ravel_multi_index(ijk.T, tuple(shape)), -vals))
    peaks: list[np.ndarray] = []
    scores: list[float] = []
    n_ker = float(max(len(occ), 1))
    for k in order[:4000]:
        pos = pos_of(ijk[k])
        if any(np.linalg.norm(pos - q) < 0.05 for q in peaks):
            continue
        peaks.append(pos)
        scores.append(float(vals[k]) / n_ker)
        if len(peaks) >= n_peaks:
            break
    out = [Transform(T.rotation, T.translation + (q - c)) for q in peaks]
    return list(zip(out, scores)) if with_scores else out


def _shift_correlation(grid: np.ndarray, shape, a: np.ndarray, b: np.ndarray, mi: np.ndarray, occ: np.ndarray):
    """``(b - a)`` float32 array: for each shift ``s`` in the box ``[a, b)`` (grid cells), the number of the
    template kernel's occupied cells ``occ`` (kernel indices ``mi``) that land on occupied ``grid`` cells."""
    # corr[s] = sum_j grid[s + j] over occupied kernel cells j (grid zero outside), for the shifts s in [a, b):
    # it reads only the grid block [a, b + kernel size - 1). Directly when the box is small (the polish's 8 cm),
    # else by FFT of that block, whose own size (the shifts plus the kernel) keeps every shift from wrapping
    ks = mi.max(axis=0) + 1
    e = np.minimum(b + ks - 1, shape)  # the grid cells any shift of the box can reach
    blk = grid[a[0] : e[0], a[1] : e[1], a[2] : e[2]]
    if int(np.prod(b - a)) * len(occ) <= 4_000_000:
        gp = np.zeros(tuple(int(x) for x in b - a + ks - 1), dtype=np.float32)
        gp[: blk.shape[0], : blk.shape[1], : blk.shape[2]] = blk
        sub = np.zeros(tuple(int(x) for x in b - a), dtype=np.float32)
        n0, n1, n2 = sub.shape
        for j0, j1, j2 in occ:
            sub += gp[j0 : j0 + n0, j1 : j1 + n1, j2 : j2 + n2]
    else:
        from scipy import fft as sfft

        ker = np.zeros(ks, dtype=np.float32)
        ker[occ[:, 0], occ[:, 1], occ[:, 2]] = 1.0
        L = tuple(sfft.next_fast_len(int(n), real=True) for n in b - a + ks - 1)
        corr = sfft.irfftn(sfft.rfftn(blk, L, workers=1) * np.conj(sfft.rfftn(ker, L, workers=1)), L, workers=1)
        # counts of cells: whole numbers up to the FFT's rounding (~1e-3 here), which must not break ties
        sub = np.rint(corr[: b[0] - a[0], : b[1] - a[1], : b[2] - a[2]])
    return sub
