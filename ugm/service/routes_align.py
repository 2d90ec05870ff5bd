"""Operator alignment calls: upload a cloud (``POST /v1/clouds``), snap a hinted template (``POST /v1/align``).

``/v1/align`` answers the ``ugm align`` JSON (``AlignmentResult.to_dict()``): the same function as the CLI.
Reading and snapping run on the heavy-work pool (bounded, 503 when full, 504 past the time limit).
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

__all__ = ["router", "PoseIn", "AlignRequest", "read_cloud_bytes", "pose_in_to_transform"]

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
    from alignment.errors import HintError
    from alignment.hint import hint_for_cloud
    from geometry import pose_from_dict

    fp = pose_from_dict(hint.model_dump(exclude_none=True), where="hint")
    try:
        return hint_for_cloud(fp, cloud_frame, where="hint")
    except HintError as e:
        raise ApiError(400, "wrong_frame", str(e)) from None


class CloudInfo(BaseModel):
    cloud_id: str
    n_points: int
    frame: str
    format: str
    dropped_nonfinite: int
    bounds_min_m: list[float]
    bounds_max_m: list[float]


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
        ..., description="The operator's hint T_cam_obj (parent: the cloud's frame, 'cam'; child 'obj')."
    )
    method: Literal["default", "baseline", "kiss"] | None = Field(
        None, description="Snap method (alignment.snap); its default when omitted."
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


def read_cloud_bytes(data: bytes, fmt: str | None, *, max_points: int, frame: str = "cam"):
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
    if frame != "cam":
        cloud = type(cloud)(cloud.points, dict(cloud.fields), frame, cloud.source, cloud.dropped_nonfinite)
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
    frame: Literal["cam"] = Query("cam", description="Frame of the points (the camera optical frame)."),
) -> CloudInfo:
    cfg = request.app.state.service_config
    data = await request.body()
    cloud, fmt = await request.app.state.heavy.run(
        "cloud", read_cloud_bytes, data, format, max_points=cfg.max_points, frame=frame
    )
    if len(cloud) == 0:
        raise ApiError(400, "empty_cloud", "the uploaded cloud has no finite points")
    cloud_id = new_id("cloud")
    request.app.state.clouds.put(cloud_id, cloud)
    lo, hi = cloud.bounds
    await audit_event(request, "cloud", cloud_id=cloud_id, n_points=len(cloud), format=fmt, bytes=len(data))
    return CloudInfo(
        cloud_id=cloud_id,
        n_points=len(cloud),
        frame=cloud.frame,
        format=fmt,
        dropped_nonfinite=int(cloud.dropped_nonfinite),
        bounds_min_m=[float(x) for x in lo],
        bounds_max_m=[float(x) for x in hi],
    )


@router.get("/v1/clouds/{cloud_id}", response_model=CloudInfo, summary="An uploaded cloud's summary")
async def get_cloud(request: Request, cloud_id: str) -> CloudInfo:
    cloud = request.app.state.clouds.require(cloud_id)
    lo, hi = cloud.bounds
    return CloudInfo(
        cloud_id=cloud_id,
        n_points=len(cloud),
        frame=cloud.frame,
        format=str(cloud.source).rsplit(".", 1)[-1] if cloud.source else "unknown",
        dropped_nonfinite=int(cloud.dropped_nonfinite),
        bounds_min_m=[float(x) for x in lo],
        bounds_max_m=[float(x) for x in hi],
    )


def run_snap(cloud: Any, template: Ref, T_cam_obj_hint: Any, settings: Any) -> dict:
    """The ``ugm align`` JSON for one hint: the application layer's snap (``ugm.tasks.snap_template``) with the
    server's ``alignment`` settings, on a heavy worker. ``template`` was resolved by
    :class:`ugm.service.paths.PathPolicy`."""
    from alignment.hint import label_result
    from ugm.tasks import snap_template

    result = snap_template(cloud, load_template(template), T_cam_obj_hint, settings=settings)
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
    T_cam_obj_hint = hint_transform(body.hint, cloud.frame)
    if not np.all(np.isfinite(T_cam_obj_hint.translation)):
        raise ApiError(400, "bad_hint", "hint translation must be finite")
    await audit_event(
        request,
        "hint",
        cloud_id=body.cloud_id,
        template=body.template,
        method=body.method,
        T_cam_obj_hint=T_cam_obj_hint.to_dict("cam", "obj"),
    )
    settings = request.app.state.config.alignment
    if body.method is not None:
        settings = settings.model_copy(update={"method": body.method})
    result = await request.app.state.heavy.run("align", run_snap, cloud, template, T_cam_obj_hint, settings)
    await audit_event(request, "snap", cloud_id=body.cloud_id, template=body.template, result=_summary(result))
    return result
