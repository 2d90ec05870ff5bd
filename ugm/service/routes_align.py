"""Operator alignment calls: upload a cloud (``POST /v1/clouds``), snap a hinted template (``POST /v1/align``).

``/v1/align`` answers the ``ugm align`` JSON (``AlignmentResult.to_dict()``): the same function as the CLI
(``ugm.tasks.snap_template``). Reading and snapping run on the heavy-work pool (bounded, 503 when full, 504 past the
time limit).

Where the cloud came from travels with it: the upload names its ``frame`` (default ``cam``) and may carry its
``camera`` (a camera object as JSON in the query); ``/v1/align`` may give a ``camera`` (it wins over the upload's),
the ``sensor`` and the ``sensor_pose`` (``T_<frame>_<sensor>``). Without a camera, an organized upload has its camera
estimated from its grid (``camera_source: estimated``), an unorganized one has none.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Request
from pydantic import BaseModel, ConfigDict, Field

from .audit import audit_event
from .errors import ApiError
from .jsonbody import JsonLimitRoute
from .paths import Ref, load_template
from .store import new_id

__all__ = ["router", "PoseIn", "CameraIn", "AlignRequest", "read_cloud_bytes", "pose_in_to_transform"]

router = APIRouter(tags=["alignment"], route_class=JsonLimitRoute)

CloudFormatName = Literal["pcd", "ply", "npy", "npz"]
_SUFFIX = {"pcd": ".pcd", "ply": ".ply", "npy": ".npy", "npz": ".npz"}


class PoseIn(BaseModel):
    """A pose in the pose-file form (docs/conventions.md): ``T_parent_child``, metres, quaternion (x, y, z, w)."""

    model_config = ConfigDict(extra="forbid")

    parent: str = Field("cam", max_length=64)
    child: str = Field("obj", max_length=64)
    translation_m: list[float] | None = Field(None, min_length=3, max_length=3)
    quaternion_xyzw: list[float] | None = Field(None, min_length=4, max_length=4)
    matrix: list[list[float]] | None = Field(None, min_length=4, max_length=4)


def pose_in_to_transform(pose: PoseIn, where: str, *, parent: str | None = None, child: str | None = None):
    """The ``geometry.Transform`` of a pose (400 naming ``where`` when it is not a rigid transform or the frames
    are not the expected ``parent``/``child``)."""
    from geometry import pose_from_dict

    fp = pose_from_dict(pose.model_dump(exclude_none=True), where=where)
    for want, got, role in ((parent, fp.parent, "parent"), (child, fp.child, "child")):
        if want is not None and got != want:
            raise ApiError(400, "wrong_frame", f"{where}: {role} frame must be {want!r}, got {got!r}")
    return fp.T


def hint_transform(hint: PoseIn, cloud_frame: str):
    """The hint's transform when it is ``T_<cloud_frame>_obj`` (:func:`alignment.hint.hint_for_cloud`, the rule
    ``ugm align`` applies too); 400 ``wrong_frame`` otherwise."""
    return hint_pose(hint, cloud_frame).T


def hint_pose(hint: PoseIn, cloud_frame: str):
    """The hint as a :class:`geometry.FramedPose` (frames and the projected flag kept, for the task) when it is
    ``T_<cloud_frame>_obj``; 400 ``wrong_frame`` otherwise."""
    from alignment.errors import HintError
    from alignment.hint import hint_for_cloud
    from geometry import pose_from_dict

    fp = pose_from_dict(hint.model_dump(exclude_none=True), where="hint")
    try:
        hint_for_cloud(fp, cloud_frame, where="hint")
    except HintError as e:
        raise ApiError(400, "wrong_frame", str(e)) from None
    return fp


class CameraIn(BaseModel):
    """A camera (datasets.Camera): pinhole intrinsics in pixels, optional OpenCV ``plumb_bob`` distortion
    ``(k1, k2, p1, p2[, k3])``. Other distortion models are refused by name (400)."""

    model_config = ConfigDict(extra="forbid")

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion_model: str | None = Field(None, max_length=64, description="none or plumb_bob.")
    distortion: list[float] | None = Field(None, max_length=16)


def camera_in(cam: CameraIn | None, where: str = "camera"):
    """The :class:`datasets.Camera` of a request's camera object (400 naming the field when it is unusable)."""
    if cam is None:
        return None
    from datasets.camera import CameraError, camera_from_dict

    try:
        return camera_from_dict(cam.model_dump(exclude_none=True), where=where)
    except CameraError as e:
        raise ApiError(400, "bad_camera", str(e)) from None


class CloudInfo(BaseModel):
    cloud_id: str
    n_points: int
    frame: str
    format: str
    dropped_nonfinite: int
    bounds_min_m: list[float]
    bounds_max_m: list[float]
    organized_shape: list[int] | None = None
    camera: dict[str, Any] | None = None


class AlignRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    cloud_id: str = Field(..., max_length=64, description="Id returned by POST /v1/clouds.")
    template: str = Field(
        ...,
        max_length=256,
        description="A template of the library (alignment.templates), e.g. 'valve', or a template file under "
        "service.template_roots (a path relative to a root, or absolute).",
    )
    hint: PoseIn = Field(
        ..., description="The operator's hint T_<frame>_obj (parent: the cloud's frame, 'cam' by default; child 'obj')."
    )
    method: Literal["default", "baseline", "kiss"] | None = Field(
        None, description="Snap method (alignment.snap); its default when omitted."
    )
    camera: CameraIn | None = Field(
        None, description="The camera that took the cloud (default: the upload's, else estimated, else none)."
    )
    sensor: Literal["auto", "kinect", "depth", "lidar", "none"] | None = Field(
        None, description="The sensor model (alignment.sensor); the server's alignment.sensor when omitted."
    )
    sensor_pose: PoseIn | None = Field(
        None,
        description="The sensor's pose in the cloud's frame, T_<frame>_<sensor> (default: the origin of a "
        "camera frame, else unknown).",
    )


def _sniff(data: bytes) -> str | None:
    head = data[:512].lstrip()
    if data[:6] == b"\x93NUMPY":
        return "npy"
    if data[:4] == b"PK\x03\x04":
        return "npz"
    if head[:3] == b"ply":
        return "ply"
    if b"VERSION" in head or head.startswith(b"# .PCD") or head.startswith(b"FIELDS"):
        return "pcd"
    return None


def read_cloud_bytes(data: bytes, fmt: str | None, *, max_points: int, frame: str = "cam", camera=None):
    """Parse uploaded bytes with the project's readers. Returns ``(Cloud, format)``; 400/413 on bad input."""
    from datasets import errors as derr
    from datasets.registry import load_cloud

    if not data:
        raise ApiError(400, "empty_body", "the request body is empty; send the bytes of a PCD, PLY, NPY or NPZ file")
    fmt = fmt or _sniff(data)
    if fmt is None:
        raise ApiError(
            400, "unknown_format", "cannot tell the cloud format from the bytes; pass ?format=pcd|ply|npy|npz"
        )
    fd, tmp = tempfile.mkstemp(prefix="ugm-upload-", suffix=_SUFFIX[fmt])
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        try:
            cloud = load_cloud(tmp, format=fmt, max_points=max_points, warn_nonfinite=False)
        except derr.TooLargeError as e:
            raise ApiError(413, "too_many_points", _upload_msg(e, tmp, fmt)) from None
        except derr.DatasetError as e:
            raise ApiError(400, type(e).__name__, _upload_msg(e, tmp, fmt)) from None
    finally:
        os.unlink(tmp)
    if len(cloud) > max_points:
        raise ApiError(
            413, "too_many_points", f"the cloud has {len(cloud)} points; the limit is {max_points} (service.max_points)"
        )
    if frame != cloud.frame or camera is not None:
        import dataclasses

        cloud = dataclasses.replace(cloud, frame=frame, camera=camera if camera is not None else cloud.camera)
    return cloud, fmt


def _upload_msg(e: Exception, tmp: str, fmt: str) -> str:
    # The reader names its temp file; the operator only knows "the upload".
    return str(e).replace(tmp, f"uploaded {fmt.upper()}")


@router.post(
    "/v1/clouds",
    response_model=CloudInfo,
    status_code=201,
    summary="Upload a cloud (PCD/PLY/NPY/NPZ bytes); returns its id",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        }
    },
)
async def upload_cloud(
    request: Request,
    format: CloudFormatName | None = Query(None, description="Cloud format; sniffed from the bytes if omitted."),
    frame: str = Query(
        "cam",
        min_length=1,
        max_length=64,
        pattern=r"^[A-Za-z0-9_./-]+$",
        description="Frame of the points: 'cam' (a camera's optical frame), or any other (a robot base, a map).",
    ),
    camera: str | None = Query(
        None,
        max_length=2048,
        description='The camera that took the cloud, a camera object as JSON: {"fx":..,"fy":..,"cx":..,"cy":..,'
        '"width":..,"height":..[,"distortion_model":"plumb_bob","distortion":[k1,k2,p1,p2,k3]]}.',
    ),
) -> CloudInfo:
    cfg = request.app.state.service_config
    cam = _camera_query(camera)
    data = await request.body()
    cloud, fmt = await request.app.state.heavy.run(
        "cloud", read_cloud_bytes, data, format, max_points=cfg.max_points, frame=frame, camera=cam
    )
    if len(cloud) == 0:
        raise ApiError(400, "empty_cloud", "the uploaded cloud has no finite points")
    cloud_id = new_id("cloud")
    request.app.state.clouds.put(cloud_id, cloud)
    lo, hi = cloud.bounds
    await audit_event(request, "cloud", cloud_id=cloud_id, n_points=len(cloud), format=fmt, bytes=len(data))
    return _cloud_info(cloud_id, cloud, fmt)


def _cloud_info(cloud_id: str, cloud: Any, fmt: str) -> CloudInfo:
    lo, hi = cloud.bounds
    return CloudInfo(
        cloud_id=cloud_id,
        n_points=len(cloud),
        frame=cloud.frame,
        format=fmt,
        dropped_nonfinite=int(cloud.dropped_nonfinite),
        bounds_min_m=[float(x) for x in lo],
        bounds_max_m=[float(x) for x in hi],
        organized_shape=None if cloud.organized_shape is None else list(cloud.organized_shape),
        camera=None if cloud.camera is None else {**cloud.camera.to_dict(), "source": cloud.camera.source},
    )


def _camera_query(text: str | None):
    """The upload's ``camera`` query (a camera object as JSON), 400 naming the problem."""
    if text is None:
        return None
    import json

    from pydantic import ValidationError

    try:
        return camera_in(CameraIn.model_validate(json.loads(text)), where="camera (query)")
    except (ValueError, ValidationError) as e:  # JSONDecodeError is a ValueError
        if isinstance(e, ApiError):
            raise
        raise ApiError(
            400, "bad_camera", f"camera (query): not a camera object ({str(e).splitlines()[0][:200]})"
        ) from None


@router.get("/v1/clouds/{cloud_id}", response_model=CloudInfo, summary="An uploaded cloud's summary")
async def get_cloud(request: Request, cloud_id: str) -> CloudInfo:
    cloud = request.app.state.clouds.require(cloud_id)
    return _cloud_info(cloud_id, cloud, str(cloud.source).rsplit(".", 1)[-1] if cloud.source else "unknown")


def run_snap(
    cloud: Any, template: Ref, hint: Any, settings: Any, camera: Any = None, sensor: Any = None, sensor_pose: Any = None
) -> dict:
    """The ``ugm align`` JSON for one hint: the application layer's snap (``ugm.tasks.snap_template``) with the
    server's ``alignment`` settings, on a heavy worker. ``template`` was resolved by
    :class:`ugm.service.paths.PathPolicy`; ``hint`` (and ``sensor_pose``) are FramedPoses in the cloud's frame."""
    from alignment.hint import label_result
    from ugm.tasks import snap_template

    result = snap_template(
        cloud, load_template(template), hint, settings=settings, camera=camera, sensor=sensor, sensor_pose=sensor_pose
    )
    return label_result(result.to_dict(), cloud.frame)


def _summary(d: dict) -> dict:
    """The small fields of a result for the audit log (no arrays)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, (str, bool, int, float)) or v is None:
            out[k] = v
        elif isinstance(v, dict) and len(str(v)) < 400:
            out[k] = v
    return out


@router.post("/v1/align", summary="Snap a template onto an uploaded cloud from the operator's hint")
async def align(request: Request, body: AlignRequest) -> dict[str, Any]:
    template = request.app.state.paths.template(body.template, "template")  # before anything is opened
    cloud = request.app.state.clouds.require(body.cloud_id)
    hint = hint_pose(body.hint, cloud.frame)
    if not np.all(np.isfinite(hint.T.translation)):
        raise ApiError(400, "bad_hint", "hint translation must be finite")
    camera = camera_in(body.camera)
    sensor_pose = None
    if body.sensor_pose is not None:
        from geometry import pose_from_dict

        sensor_pose = pose_from_dict(body.sensor_pose.model_dump(exclude_none=True), where="sensor_pose")
        if sensor_pose.parent != cloud.frame:
            raise ApiError(
                400,
                "wrong_frame",
                f"sensor_pose: its parent frame is {sensor_pose.parent!r} but the cloud's points are in "
                f"{cloud.frame!r}; give it as T_{cloud.frame}_<sensor>",
            )
    await audit_event(
        request,
        "hint",
        cloud_id=body.cloud_id,
        template=body.template,
        method=body.method,
        T_cam_obj_hint=hint.T.to_dict(cloud.frame, "obj"),
    )
    settings = request.app.state.config.alignment
    if body.method is not None:
        settings = settings.model_copy(update={"method": body.method})
    result = await request.app.state.heavy.run(
        "align", run_snap, cloud, template, hint, settings, camera, body.sensor, sensor_pose
    )
    await audit_event(request, "snap", cloud_id=body.cloud_id, template=body.template, result=_summary(result))
    return result
