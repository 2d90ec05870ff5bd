"""alignment: snap operator-hinted templates onto clouds and say whether the result can be trusted.

>>> from alignment import snap, get_template
>>> result = snap(cloud, get_template("valve"), T_cam_obj_hint)      # AlignmentResult
>>> result.T_cam_obj, result.trusted, result.confidence

See ``docs/alignment.md``. Heavy libraries (Open3D, kiss-icp) load on first use.
"""

from .errors import (
    AlignmentError,
    CalibrationError,
    HintError,
    ObjectNotInViewError,
    TemplateError,
    TemplateFileNotFoundError,
    UnknownTemplateError,
)
from .snap import METHODS, AlignmentResult, Method, SnapParams, snap
from .templates import Template, get_template, list_templates

__all__ = [
    "snap",
    "AlignmentResult",
    "SnapParams",
    "Method",
    "METHODS",
    "Template",
    "get_template",
    "list_templates",
    "AlignmentError",
    "TemplateError",
    "UnknownTemplateError",
    "TemplateFileNotFoundError",
    "HintError",
    "ObjectNotInViewError",
    "CalibrationError",
]
