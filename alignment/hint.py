"""The operator's hint against the cloud it is given for: one frame rule for ``ugm align`` and the service.

A hint is ``T_<cloud frame>_obj``: its parent must be the frame the cloud's points are in (``Cloud.frame``, ``cam``
for camera clouds) and its child the template's frame ``obj`` (docs/conventions.md). A hint in any other frame
(``base``, say) would be applied to the points as if it were in theirs, and the snap would start from the wrong
place without a word; so it is refused, naming both frames. The snapped pose is then labelled with the cloud's
frame.
"""

from __future__ import annotations

from typing import Any

from geometry import FramedPose, Transform

from .errors import HintError

__all__ = ["HINT_CHILD", "hint_for_cloud", "label_result"]

#: The hint's child frame: the template's object frame.
HINT_CHILD = "obj"


def hint_for_cloud(hint: FramedPose, cloud_frame: str, *, where: str = "hint") -> Transform:
    """``hint.T`` when ``hint`` is ``T_<cloud_frame>_obj``; else :class:`HintError` naming ``where`` and the
    frames."""
    if hint.parent != cloud_frame:
        raise HintError(
            f"{where}: the hint's parent frame is {hint.parent!r} but the cloud's points are in {cloud_frame!r}; "
            f"give the hint as T_{cloud_frame}_{HINT_CHILD} (parent {cloud_frame!r}, child {HINT_CHILD!r})"
        )
    if hint.child != HINT_CHILD:
        raise HintError(
            f"{where}: the hint's child frame is {hint.child!r}; it must be {HINT_CHILD!r}, the template's frame "
            f"(give the hint as T_{cloud_frame}_{HINT_CHILD})"
        )
    return hint.T


def label_result(result: dict[str, Any], cloud_frame: str) -> dict[str, Any]:
    """The ``ugm align`` JSON (``AlignmentResult.to_dict()``) with its pose labelled ``T_<cloud_frame>_obj``
    (the key stays ``T_cam_obj``, the pose's ``parent`` names the cloud's frame)."""
    pose = dict(result["T_cam_obj"])
    pose["parent"], pose["child"] = cloud_frame, HINT_CHILD
    return {**result, "T_cam_obj": pose}
