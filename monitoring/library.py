"""The trajectory library: one SQLite file of labelled executions.

One row per execution: the series (``t`` (N,) float64 seconds, ``q`` (N, J) float64 joint positions or recorded
channels, optional ``ee`` (N, 7) float64 end-effector pose ``[x, y, z, qx, qy, qz, qw]`` of ``T_base_tool`` by FK,
metres), channel names, label, robot, task, seed, misalignment (degrees and centimetres, as reported), slip time
(seconds from the start, NULL when the grasp held) and free JSON metadata. A second table caches the plans the
simulated executions share (so a re-run of ``library grow`` executes the same plan). Arrays are stored as ``.npy`` bytes
(self-describing dtype and shape, no pickles).

Safety: WAL journal, one transaction per execution (a record is either all there or absent), a schema version
(``PRAGMA user_version``) and an application id checked on open, ``PRAGMA quick_check`` on open and
:meth:`Library.integrity_check` on demand. One connection per Library object, guarded by a lock, so the service's
threads can share it.

Import/export: the foundation's NPZ trajectory format (:func:`datasets.save_trajectory`), one file per record,
the record fields in ``meta``.
"""

from __future__ import annotations

import io
import json
import sqlite3
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datasets import Trajectory

from .dtw import check_series, check_times
from .errors import LibraryError, SeriesError, UnknownRecordError

__all__ = ["Library", "LibraryRecord", "RecordSummary", "SCHEMA_VERSION"]

SCHEMA_VERSION = 1
#: "UGML" as a 32-bit integer: marks the file as a ugm library.
APPLICATION_ID = 0x55474D4C

_SCHEMA = """
CREATE TABLE IF NOT EXISTS executions (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    robot TEXT NOT NULL,
    task TEXT NOT NULL,
    grow_index INTEGER,
    seed INTEGER,
    label TEXT NOT NULL,
    slip_time_s REAL,
    misalignment_deg REAL,
    misalignment_cm REAL,
    n_samples INTEGER NOT NULL,
    n_channels INTEGER NOT NULL,
    channel_names TEXT NOT NULL,
    t BLOB NOT NULL,
    q BLOB NOT NULL,
    ee BLOB,
    meta TEXT NOT NULL,
    created_unix_s REAL NOT NULL,
    UNIQUE (robot, task, grow_index)
);
CREATE INDEX IF NOT EXISTS executions_robot_task ON executions (robot, task);
CREATE TABLE IF NOT EXISTS plans (
    key TEXT PRIMARY KEY,
    plan TEXT NOT NULL,
    created_unix_s REAL NOT NULL
);
"""


def _to_blob(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _from_blob(b: bytes | None) -> np.ndarray | None:
    if b is None:
        return None
    return np.load(io.BytesIO(b), allow_pickle=False)


@dataclass(frozen=True)
class RecordSummary:
    """One library row without its arrays."""

    id: int
    robot: str
    task: str
    label: str
    n_samples: int
    n_channels: int
    duration_s: float
    seed: int | None
    grow_index: int | None
    slip_time_s: float | None
    misalignment_deg: float | None
    misalignment_cm: float | None

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True, eq=False)
class LibraryRecord:
    """One execution with its arrays (see the module docstring for shapes and units)."""

    id: int
    robot: str
    task: str
    label: str
    t: np.ndarray
    q: np.ndarray
    channel_names: tuple[str, ...]
    ee: np.ndarray | None = None
    seed: int | None = None
    grow_index: int | None = None
    slip_time_s: float | None = None
    misalignment_deg: float | None = None
    misalignment_cm: float | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def to_trajectory(self) -> Trajectory:
        meta = dict(self.meta)
        meta.update(
            library_id=self.id,
            robot=self.robot,
            task=self.task,
            seed=self.seed,
            grow_index=self.grow_index,
            slip_time=self.slip_time_s,
            misalignment_deg=self.misalignment_deg,
            misalignment_cm=self.misalignment_cm,
        )
        return Trajectory(self.t, self.q, self.channel_names, self.label, meta)

    def summary(self) -> RecordSummary:
        return RecordSummary(
            self.id,
            self.robot,
            self.task,
            self.label,
            len(self.t),
            self.q.shape[1],
            float(self.t[-1] - self.t[0]) if len(self.t) else 0.0,
            self.seed,
            self.grow_index,
            self.slip_time_s,
            self.misalignment_deg,
            self.misalignment_cm,
        )


def _opt_float(v) -> float | None:
    return None if v is None else float(v)


class Library:
    """A trajectory library in one SQLite file (created when missing unless ``create=False``)."""

    def __init__(self, path: str | Path, *, create: bool = True):
        self.path = Path(path)
        if self.path.is_dir():
            raise LibraryError(f"{self.path}: is a folder, not a library file")
        if not self.path.exists() and not create:
            raise LibraryError(f"{self.path}: no such library file")
        if not self.path.parent.is_dir():
            raise LibraryError(f"{self.path}: the folder {self.path.parent} does not exist")
        self._lock = threading.RLock()
        try:
            self._conn = sqlite3.connect(self.path, check_same_thread=False, timeout=30.0, isolation_level=None)
            self._init()
        except sqlite3.DatabaseError as e:
            raise LibraryError(f"{self.path}: not a usable library ({e})") from None

    # ------------------------------------------------------------------ setup
    def _init(self) -> None:
        c = self._conn
        app_id = c.execute("PRAGMA application_id").fetchone()[0]
        version = c.execute("PRAGMA user_version").fetchone()[0]
        tables = {r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if tables and app_id != APPLICATION_ID:
            raise LibraryError(f"{self.path}: an SQLite file, but not a ugm trajectory library")
        if app_id == APPLICATION_ID and version != SCHEMA_VERSION:
            raise LibraryError(
                f"{self.path}: library schema version {version}; this ugm reads version {SCHEMA_VERSION}"
            )
        c.execute("PRAGMA journal_mode=WAL")
        c.execute("PRAGMA synchronous=NORMAL")
        c.execute("PRAGMA foreign_keys=ON")
        ok = c.execute("PRAGMA quick_check").fetchone()[0]
        if ok != "ok":
            raise LibraryError(f"{self.path}: failed the SQLite integrity check ({ok})")
        if not tables:
            with self._tx():
                for stmt in filter(str.strip, _SCHEMA.split(";")):
                    c.execute(stmt)
                c.execute(f"PRAGMA application_id={APPLICATION_ID}")
                c.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    class _Tx:
        def __init__(self, lib: Library):
            self.lib = lib

        def __enter__(self):
            self.lib._lock.acquire()
            self.lib._conn.execute("BEGIN IMMEDIATE")
            return self.lib._conn

        def __exit__(self, et, ev, tb):
            try:
                self.lib._conn.execute("COMMIT" if et is None else "ROLLBACK")
            finally:
                self.lib._lock.release()
            return False

    def _tx(self) -> Library._Tx:
        return Library._Tx(self)

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> Library:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def integrity_check(self) -> None:
        """Full ``PRAGMA integrity_check`` plus a check that every record's arrays decode with the stored
        shapes. Raises :class:`LibraryError` naming the first problem."""
        with self._lock:
            res = [r[0] for r in self._conn.execute("PRAGMA integrity_check")]
            if res != ["ok"]:
                raise LibraryError(f"{self.path}: integrity check failed: {'; '.join(res[:5])}")
            for row in self._conn.execute("SELECT id, n_samples, n_channels, t, q FROM executions"):
                try:
                    t, q = _from_blob(row[3]), _from_blob(row[4])
                except ValueError as e:
                    raise LibraryError(f"{self.path}: record {row[0]}: arrays do not decode ({e})") from None
                if t.shape != (row[1],) or q.shape != (row[1], row[2]):
                    raise LibraryError(
                        f"{self.path}: record {row[0]}: arrays {t.shape}/{q.shape} do not match "
                        f"the stored size ({row[1]} x {row[2]})"
                    )

    # ------------------------------------------------------------------ writing
    def add(
        self,
        traj: Trajectory,
        *,
        robot: str,
        task: str,
        label: str | None = None,
        seed: int | None = None,
        grow_index: int | None = None,
        slip_time_s: float | None = None,
        misalignment_deg: float | None = None,
        misalignment_cm: float | None = None,
        ee: np.ndarray | None = None,
        meta: dict[str, Any] | None = None,
    ) -> int:
        """Store one execution in one transaction and return its id. ``label`` defaults to ``traj.label``.

        Raises :class:`SeriesError` for unusable arrays and :class:`LibraryError` when ``(robot, task,
        grow_index)`` is already stored.
        """
        label = label if label is not None else traj.label
        if not label:
            raise SeriesError("a library execution needs a label (e.g. success or failure)")
        if not robot or not task:
            raise SeriesError("a library execution needs a robot and a task name")
        q = check_series(traj.q, min_length=1, what="execution q")
        t = check_times(traj.t, len(q), what="execution t")
        if ee is not None:
            ee = np.asarray(ee, dtype=np.float64)
            if ee.shape != (len(t), 7) or not np.all(np.isfinite(ee)):
                raise SeriesError(f"execution ee must be a finite ({len(t)}, 7) array, got {ee.shape}")
        m = dict(traj.meta)
        m.update(meta or {})
        row = (
            robot,
            task,
            grow_index,
            seed,
            label,
            _opt_float(slip_time_s),
            _opt_float(misalignment_deg),
            _opt_float(misalignment_cm),
            len(t),
            q.shape[1],
            json.dumps(list(traj.joint_names)),
            _to_blob(t),
            _to_blob(q),
            None if ee is None else _to_blob(ee),
            json.dumps(m, default=_json_default),
            time.time(),
        )
        try:
            with self._tx() as c:
                cur = c.execute(
                    "INSERT INTO executions (robot, task, grow_index, seed, label, slip_time_s, misalignment_deg,"
                    " misalignment_cm, n_samples, n_channels, channel_names, t, q, ee, meta, created_unix_s)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    row,
                )
                return int(cur.lastrowid)
        except sqlite3.IntegrityError:
            raise LibraryError(f"{self.path}: {robot}/{task} execution #{grow_index} is already stored") from None

    # ------------------------------------------------------------------ reading
    _COLS = (
        "id, robot, task, label, n_samples, n_channels, t, seed, grow_index, slip_time_s, misalignment_deg,"
        " misalignment_cm"
    )

    def list(self, robot: str | None = None, task: str | None = None) -> list[RecordSummary]:
        """Summaries of the stored executions (optionally of one robot / task), by id."""
        where, args = self._where(robot, task)
        with self._lock:
            rows = self._conn.execute(f"SELECT {self._COLS} FROM executions{where} ORDER BY id", args).fetchall()
        out = []
        for r in rows:
            t = _from_blob(r[6])
            out.append(
                RecordSummary(
                    r[0],
                    r[1],
                    r[2],
                    r[3],
                    r[4],
                    r[5],
                    float(t[-1] - t[0]) if len(t) else 0.0,
                    r[7],
                    r[8],
                    r[9],
                    r[10],
                    r[11],
                )
            )
        return out

    def count(self, robot: str | None = None, task: str | None = None) -> int:
        where, args = self._where(robot, task)
        with self._lock:
            return int(self._conn.execute(f"SELECT COUNT(*) FROM executions{where}", args).fetchone()[0])

    def grow_indices(self, robot: str, task: str) -> set[int]:
        """The ``grow_index`` values already stored for this robot and task."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT grow_index FROM executions WHERE robot=? AND task=? AND grow_index IS NOT NULL", (robot, task)
            ).fetchall()
        return {int(r[0]) for r in rows}

    def get(self, id: int) -> LibraryRecord:
        with self._lock:
            r = self._conn.execute("SELECT * FROM executions WHERE id=?", (int(id),)).fetchone()
        if r is None:
            raise UnknownRecordError(f"{self.path}: no execution with id {id}")
        return self._record(r)

    def records(self, robot: str | None = None, task: str | None = None) -> list[LibraryRecord]:
        """All executions with their arrays (optionally of one robot / task), by id."""
        where, args = self._where(robot, task)
        with self._lock:
            rows = self._conn.execute(f"SELECT * FROM executions{where} ORDER BY id", args).fetchall()
        return [self._record(r) for r in rows]

    @staticmethod
    def _where(robot, task) -> tuple[str, tuple]:
        conds, args = [], []
        if robot is not None:
            conds.append("robot=?")
            args.append(robot)
        if task is not None:
            conds.append("task=?")
            args.append(task)
        return (" WHERE " + " AND ".join(conds) if conds else ""), tuple(args)

    def _record(self, r) -> LibraryRecord:
        (id_, robot, task, grow_index, seed, label, slip, mis_deg, mis_cm, n, c, names, t, q, ee, meta, _) = r
        return LibraryRecord(
            id_,
            robot,
            task,
            label,
            _from_blob(t),
            _from_blob(q),
            tuple(json.loads(names)),
            _from_blob(ee),
            seed,
            grow_index,
            slip,
            mis_deg,
            mis_cm,
            json.loads(meta),
        )

    # ------------------------------------------------------------------ plan cache
    def get_plan(self, key: str) -> dict | None:
        """A cached plan (``Plan.to_dict()`` form plus its meta) by key, or None."""
        with self._lock:
            r = self._conn.execute("SELECT plan FROM plans WHERE key=?", (key,)).fetchone()
        return None if r is None else json.loads(r[0])

    def put_plan(self, key: str, plan: dict) -> None:
        with self._tx() as c:
            c.execute(
                "INSERT OR REPLACE INTO plans (key, plan, created_unix_s) VALUES (?, ?, ?)",
                (key, json.dumps(plan, default=_json_default), time.time()),
            )

    # ------------------------------------------------------------------ NPZ import / export
    def export_npz(self, out_dir: str | Path, *, robot: str | None = None, task: str | None = None) -> list[Path]:
        """Write every record as ``<out_dir>/<id>_<robot>_<task>_<label>.npz`` (our NPZ trajectory format,
        atomic writes; the end-effector poses, when stored, go in ``meta["ee"]``). Returns the paths."""
        from datasets import save_trajectory

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = []
        for rec in self.records(robot, task):
            traj = rec.to_trajectory()
            if rec.ee is not None:
                traj = Trajectory(traj.t, traj.q, traj.joint_names, traj.label, {**traj.meta, "ee": rec.ee.tolist()})
            paths.append(save_trajectory(out / f"{rec.id:06d}_{rec.robot}_{rec.task}_{rec.label}.npz", traj))
        return paths

    def import_npz(
        self, paths: Iterable[str | Path], *, robot: str | None = None, task: str | None = None
    ) -> list[int]:
        """Add NPZ trajectories (as exported, or any with a label); robot/task from the arguments or ``meta``."""
        from datasets import load_trajectory

        ids = []
        for p in paths:
            tr = load_trajectory(p)
            m = dict(tr.meta)
            r = robot or m.pop("robot", None)
            k = task or m.pop("task", None)
            if not r or not k:
                raise SeriesError(f"{p}: no robot/task in its meta; pass robot= and task=")
            ee = m.pop("ee", None)
            for key in ("library_id", "robot", "task"):
                m.pop(key, None)
            ids.append(
                self.add(
                    Trajectory(tr.t, tr.q, tr.joint_names, tr.label, {}),
                    robot=r,
                    task=k,
                    label=tr.label,
                    seed=m.pop("seed", None),
                    grow_index=m.pop("grow_index", None),
                    slip_time_s=m.pop("slip_time", None),
                    misalignment_deg=m.pop("misalignment_deg", None),
                    misalignment_cm=m.pop("misalignment_cm", None),
                    ee=None if ee is None else np.asarray(ee),
                    meta=m,
                )
            )
        return ids


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
