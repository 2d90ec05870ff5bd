"""Files a request may make the server read: ``template`` (``/v1/align``, ``/v1/plan``) and ``robot``
(``/v1/plan``) are names from the library, or files under ``service.template_roots`` / ``service.robot_roots``.

:class:`PathPolicy` turns a request's value into a :class:`Ref` **before anything is opened**: a library name
maps to its shipped file; any other value is joined to each root (or taken as is when absolute), resolved with
``os.path.realpath(strict=True)`` (symlinks and ``..`` included; that call only ``lstat``\\ s and ``readlink``\\ s)
and accepted only when the real path is a regular file inside a root, with an accepted suffix. Everything else,
an unknown name, a missing file, a file outside the roots, a directory, a ``file://`` URL, gets one reply per
field (404, the same code and the same detail, which never echoes the value): the reply says nothing about what
exists on the server.

Loading (:func:`load_template`, :func:`load_robot_ref`, on a heavy worker) re-checks what a file names itself
before that is opened: a template YAML's ``file:``, a PLY's ``TextureFile`` (trimesh would open it), a URDF's
mesh ``filename``\\ s, each against the same roots. OBJ and glTF files name materials and buffers in more ways
than are checked here, so the API does not read them (the CLI does). A file that does not load answers 400
``<field>: not a valid template file`` (or robot file): parse errors quote the file, so they never reach the
reply (they go to the log, with the path).
"""

from __future__ import annotations

import logging
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ugm.config import ConfigError

from .errors import ApiError

__all__ = ["Ref", "PathPolicy", "load_template", "load_robot_ref", "TEMPLATE_SUFFIXES", "ROBOT_SUFFIXES"]

log = logging.getLogger("ugm.service")

#: Template files the API reads: template YAML, meshes and point-cloud models that name no further file.
TEMPLATE_SUFFIXES = frozenset({".yaml", ".yml", ".stl", ".off", ".ply", ".pcd", ".xyz", ".pts", ".npy", ".npz"})
#: Files a template YAML's ``file:`` may name (not another YAML).
TEMPLATE_DATA_SUFFIXES = TEMPLATE_SUFFIXES - {".yaml", ".yml"}
ROBOT_SUFFIXES = frozenset({".urdf"})
_PLY_HEADER_MAX = 64 * 1024


@dataclass(frozen=True)
class Ref:
    """What a request's ``template`` or ``robot`` resolved to (picklable, for the heavy workers).

    kind : ``library`` (a shipped template YAML / a named robot) or ``file`` (under a root).
    path : the real path of the file; for a named robot, its name.
    field : the request field, for messages.
    roots : the real roots of that field (files a file names must be inside them too).
    """

    kind: Literal["library", "file"]
    path: str
    field: str
    roots: tuple[str, ...] = ()


def _real_roots(roots: Sequence[str], key: str) -> tuple[str, ...]:
    out = []
    for i, r in enumerate(roots, 1):
        try:
            real = os.path.realpath(os.path.expanduser(str(r)), strict=True)
        except (OSError, ValueError):
            raise ConfigError(f"{key} entry {i} ({r}): folder not found") from None
        if not os.path.isdir(real):
            raise ConfigError(f"{key} entry {i} ({r}): not a folder")
        out.append(real)
    return tuple(out)


def _inside(real: str, roots: Sequence[str]) -> bool:
    return any(real == r or real.startswith(r.rstrip(os.sep) + os.sep) for r in roots)


def resolve_under(value: str, roots: Sequence[str], suffixes: frozenset[str], *, base: str | None = None) -> str | None:
    """The real path of ``value`` when it is a regular file inside one of ``roots`` (real paths) with one of
    ``suffixes``; else None. A relative ``value`` is tried against ``base`` (when given) or each root in turn.
    Opens nothing: ``realpath`` resolves with ``lstat``/``readlink``, the file test is a ``stat``."""
    if not roots or not isinstance(value, str) or not value or "\x00" in value:
        return None
    if os.path.isabs(value):
        candidates = [value]
    else:
        candidates = [os.path.join(base, value)] if base is not None else [os.path.join(r, value) for r in roots]
    for c in candidates:
        try:
            real = os.path.realpath(c, strict=True)
            st = os.stat(real)
        except (OSError, ValueError, RuntimeError):
            continue
        if stat.S_ISREG(st.st_mode) and _inside(real, roots) and Path(real).suffix.lower() in suffixes:
            return real
    return None


class PathPolicy:
    """The names and roots a service accepts (built once per app from its :class:`ugm.config.ServiceConfig`)."""

    def __init__(self, template_roots: Sequence[str] = (), robot_roots: Sequence[str] = ()) -> None:
        from alignment.templates import LIBRARY_DIR

        self.template_roots = _real_roots(template_roots, "service.template_roots")
        self.robot_roots = _real_roots(robot_roots, "service.robot_roots")
        self._templates = _library_templates(LIBRARY_DIR)
        self._robot_names: tuple[str, ...] | None = None

    @property
    def _robots(self) -> tuple[str, ...]:
        if self._robot_names is None:  # planning imports pinocchio: only when a plan is asked for
            from planning.robots import ROBOT_NAMES

            self._robot_names = tuple(ROBOT_NAMES)
        return self._robot_names

    @classmethod
    def from_config(cls, cfg: Any) -> PathPolicy:
        return cls(getattr(cfg, "template_roots", ()), getattr(cfg, "robot_roots", ()))

    def template(self, value: str, field: str = "template") -> Ref:
        """The template a request names, or 404 ``unknown_template`` (one reply for every refused value)."""
        if value in self._templates:
            return Ref("library", self._templates[value], field)
        real = resolve_under(value, self.template_roots, TEMPLATE_SUFFIXES)
        if real is not None:
            return Ref("file", real, field, self.template_roots)
        names = ", ".join(sorted(self._templates))
        raise ApiError(
            404,
            "unknown_template",
            f"{field}: not a template of the library ({names}) nor a template file under service.template_roots",
        )

    def robot(self, value: str, field: str = "robot") -> Ref:
        """The robot a request names, or 404 ``unknown_robot`` (one reply for every refused value)."""
        if value in self._robots:
            return Ref("library", value, field)
        real = resolve_under(value, self.robot_roots, ROBOT_SUFFIXES)
        if real is not None:
            return Ref("file", real, field, self.robot_roots)
        raise ApiError(
            404,
            "unknown_robot",
            f"{field}: not a robot of the library ({', '.join(self._robots)}) "
            "nor a URDF file under service.robot_roots",
        )


def _library_templates(folder: Path) -> dict[str, str]:
    """``{name: yaml path}`` of the shipped library: each file's stem and its ``name:`` (as ``get_template``)."""
    import yaml

    out: dict[str, str] = {}
    for p in sorted(Path(folder).glob("*.yaml")):
        out.setdefault(p.stem, str(p))
        try:
            d = yaml.safe_load(p.read_text())
        except (OSError, yaml.YAMLError):
            continue
        if isinstance(d, dict) and isinstance(d.get("name"), str):
            out.setdefault(d["name"], str(p))
    return out


# ---------------------------------------------------------------------------------------------- loading (workers)
def _invalid(ref: Ref, what: str, e: BaseException | str) -> ApiError:
    # The reason stays in the server log: it may quote the file (YAML and PCD errors do).
    log.warning("refused a %s file", what, extra={"field": ref.field, "path": ref.path, "reason": str(e)[:500]})
    return ApiError(400, f"invalid_{what}", f"{ref.field}: not a valid {what} file")


def _check_ply(path: str) -> None:
    """Refuse a PLY whose header names a texture file (trimesh would open it wherever it is)."""
    with open(path, "rb") as f:
        head = f.read(_PLY_HEADER_MAX)
    end = head.find(b"end_header")
    if end < 0:
        raise ValueError("no end_header in the first 64 KiB")
    if b"texturefile" in head[:end].lower():
        raise ValueError("the PLY names a texture file")


def load_template(ref: Ref) -> Any:
    """The :class:`alignment.templates.Template` of ``ref`` (400 ``invalid_template`` when a file does not load
    or names a file outside the roots)."""
    from alignment.templates import get_template, load_template_yaml, template_from_dict

    if ref.kind == "library":
        return load_template_yaml(ref.path)
    try:
        suffix = Path(ref.path).suffix.lower()
        if suffix in (".yaml", ".yml"):
            import yaml

            d = yaml.safe_load(Path(ref.path).read_text())
            if not isinstance(d, dict):
                raise ValueError("not a mapping")
            d = dict(d)
            f = d.get("file")
            if f is not None:
                real = resolve_under(f, ref.roots, TEMPLATE_DATA_SUFFIXES, base=os.path.dirname(ref.path))
                if real is None:
                    raise ValueError("its 'file' is not a mesh or cloud file under service.template_roots")
                if real.lower().endswith(".ply"):
                    _check_ply(real)
                d["file"] = real  # exactly the checked file
            return template_from_dict(d, where=Path(ref.path).name, base_dir=Path(ref.path).parent)
        if suffix == ".ply":
            _check_ply(ref.path)
        return get_template(ref.path)
    except Exception as e:  # any reader's error, whatever its type: the reply must not carry its text
        raise _invalid(ref, "template", f"{type(e).__name__}: {e}") from None


def _mesh_refs_inside(urdf_path: str, text: str, roots: Sequence[str], package_dirs: Sequence[str]) -> None:
    """Every mesh a URDF names must be a file inside ``roots`` (``package://`` ones under ``package_dirs``)."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(text)
    base = os.path.dirname(urdf_path)
    for el in root.iter():
        name = el.get("filename")
        if name is None:
            continue
        if name.startswith("package://"):
            rest = name[len("package://") :]
            found = [
                resolve_under(os.path.join(d, rest), roots, frozenset({Path(rest).suffix.lower()}))
                for d in package_dirs
            ]
            if not any(found) or ".." in Path(rest).parts:
                raise ValueError(f"mesh {name} is not under the robot's package folders")
            continue
        if name.startswith("file://"):
            name = name[len("file://") :]
        if resolve_under(name, roots, frozenset({Path(name).suffix.lower()}), base=base) is None:
            raise ValueError(f"mesh {name} is not under service.robot_roots")


def load_robot_ref(ref: Ref) -> Any:
    """The :class:`planning.robots.RobotModel` of ``ref`` (400 ``invalid_robot`` when a URDF does not load or
    names a mesh outside the roots)."""
    from planning.robots import load_robot

    if ref.kind == "library":
        return load_robot(ref.path)
    try:
        text = Path(ref.path).read_text()
        here = os.path.dirname(ref.path)
        pkgs = [d for d in (here, os.path.dirname(here)) if _inside(d, ref.roots)]
        _mesh_refs_inside(ref.path, text, ref.roots, pkgs)
        return load_robot(ref.path, package_dirs=pkgs)
    except Exception as e:  # pinocchio and XML errors quote the file
        raise _invalid(ref, "robot", f"{type(e).__name__}: {e}") from None
