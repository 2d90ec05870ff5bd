"""The trajectory library: one SQLite file of labelled executions.

One row per execution: robot, task and *representation* (what ``q`` holds, :mod:`monitoring.representation`:
``joint`` positions, or ``task`` channels relative to the valve and the grasp), the series (``t`` (N,) float64
seconds, ``q`` (N, C) float64 channels, optional ``ee`` (N, 7) float64 end-effector pose ``[x, y, z, qx, qy, qz,
qw]`` of ``T_base_tool`` by FK, metres, optional ``raw`` (N, R) float64 recorded channels -- joint positions,
efforts, gripper width, wrist wrench -- from which the representation was made), channel names, label, outcome
(:data:`monitoring.physics.valve.OUTCOMES`), the physical event time (seconds from the start: slip start, stall,
contact lost; NULL for a success), seed, misalignment (degrees and centimetres, as reported), the placement and
the plan it ran (``plan_id``: the plan cache key), free JSON metadata and a content hash (:func:`content_hash`,
unique: one execution is stored once). Further tables cache the plans (so a re-run of ``library grow`` executes
the same plans), how the library was grown (``grows``: a re-run with another seed or placement count is refused)
and the monitor's tuned fits (``fits``, keyed by the library's content digest, :meth:`Library.digest`). Arrays are
stored as ``.npy`` bytes (self-describing dtype and shape, no pickles).

Safety: WAL journal with ``synchronous=FULL`` (a returned ``add`` is on disk, also across a power loss), one
transaction per execution (a record is either all there or absent), a schema version (``PRAGMA user_version``)
and an application id checked on open, ``PRAGMA quick_check`` on open and :meth:`Library.integrity_check` on
demand. Only a path that does not exist is made into a library (built under a temporary name, then linked into
place); an existing file must already be one (a 0-byte or foreign file is refused, never initialised). A version-1
or version-2 library is migrated in place in one transaction (its executions become representation ``joint``).
A record that cannot be read back (undecodable array, sizes that disagree with the stored ones, bad JSON) is
skipped and counted by every read that lists records
(:meth:`Library.scan`), and refused by :meth:`Library.get`. Samples are checked by :mod:`monitoring.limits`
before they are stored. One connection per Library object, guarded by a lock, so the service's threads can share
it.

Import/export: the foundation's NPZ trajectory format (:func:`datasets.save_trajectory`), one file per record,
the record fields in ``meta``; importing a file whose execution is already stored skips it.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import os
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datasets import Trajectory

from .dtw import check_series, check_times
from .errors import (
    CorruptRecordError,
    DuplicateRecordError,
    LibraryError,
    MonitoringError,
    SeriesError,
    UnknownRecordError,
)
from .limits import SensorRange, sample_limits

__all__ = [
    "Library",
    "LibraryRecord",
    "RecordSummary",
    "SkippedRecord",
    "LibraryScan",
    "ImportResult",
    "content_hash",
    "SCHEMA_VERSION",
]

#: 3: ``executions.representation`` (in the grow-index key), ``outcome``, ``event_time_s`` (version 2's
#: ``slip_time_s``), ``placement``, ``plan_id``, ``raw`` / ``raw_channel_names``; tables ``grows`` and ``fits``.
#: 2: ``executions.content_hash`` with a UNIQUE index. Versions 1 and 2 are migrated on open.
SCHEMA_VERSION = 3
#: "UGML" as a 32-bit integer: marks the file as a ugm library.
APPLICATION_ID = 0x55474D4C
_SQLITE_MAGIC = b"SQLite format 3\x00"
_TABLES = ("executions", "plans", "grows", "fits")

_EXECUTIONS = """
CREATE TABLE {name} (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    robot TEXT NOT NULL,
    task TEXT NOT NULL,
    representation TEXT NOT NULL DEFAULT 'joint',
    grow_index INTEGER,
    seed INTEGER,
    label TEXT NOT NULL,
    outcome TEXT,
    event_time_s REAL,
    misalignment_deg REAL,
    misalignment_cm REAL,
    placement INTEGER,
    plan_id TEXT,
    n_samples INTEGER NOT NULL,
    n_channels INTEGER NOT NULL,
    channel_names TEXT NOT NULL,
    t BLOB NOT NULL,
    q BLOB NOT NULL,
    ee BLOB,
    raw BLOB,
    raw_channel_names TEXT,
    meta TEXT NOT NULL,
    created_unix_s REAL NOT NULL,
    content_hash TEXT,
    UNIQUE (robot, task, representation, grow_index)
)"""
_INDEXES = """
CREATE INDEX executions_robot_task ON executions (robot, task, representation);
CREATE UNIQUE INDEX executions_content_hash ON executions (content_hash)"""
_V3_TABLES = """
CREATE TABLE grows (
    robot TEXT NOT NULL,
    task TEXT NOT NULL,
    representation TEXT NOT NULL,
    spec TEXT NOT NULL,
    PRIMARY KEY (robot, task, representation)
);
CREATE TABLE fits (
    robot TEXT NOT NULL,
    task TEXT NOT NULL,
    representation TEXT NOT NULL,
    digest TEXT NOT NULL,
    fit TEXT NOT NULL,
    created_unix_s REAL NOT NULL,
    PRIMARY KEY (robot, task, representation, digest)
)"""
_SCHEMA = (
    _EXECUTIONS.format(name="executions")
    + ";"
    + _INDEXES
    + """;
CREATE TABLE plans (
    key TEXT PRIMARY KEY,
    plan TEXT NOT NULL,
    created_unix_s REAL NOT NULL
);"""
    + _V3_TABLES
)
#: Version-2 columns, copied as they are into version 3 (``slip_time_s`` becomes ``event_time_s``).
_V2_COLUMNS = (
    "id, robot, task, grow_index, seed, label, slip_time_s, misalignment_deg, misalignment_cm, n_samples, n_channels,"
    " channel_names, t, q, ee, meta, created_unix_s, content_hash"
)
_V3_FROM_V2 = (
    "id, robot, task, grow_index, seed, label, event_time_s, misalignment_deg, misalignment_cm, n_samples,"
    " n_channels, channel_names, t, q, ee, meta, created_unix_s, content_hash"
)


def _to_blob(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


class _Corrupt(Exception):
    """A stored field that does not decode (internal: becomes a skip or a CorruptRecordError)."""


def _npy_header(b, what: str) -> tuple[tuple[int, ...], int]:
    """The shape of a stored ``.npy`` blob and the offset of its data, after checking that it is float64 and
    that the data length matches the shape (no decoding of the data)."""
    if not isinstance(b, bytes | bytearray | memoryview):
        raise _Corrupt(f"{what} is not a blob ({type(b).__name__})")
    f = io.BytesIO(b)
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise _Corrupt(f"{what}: unsupported .npy version {version}")
    except _Corrupt:
        raise
    except Exception as e:  # numpy raises ValueError / SyntaxError / EOFError on damaged headers
        raise _Corrupt(f"{what} does not decode ({type(e).__name__}: {e})") from None
    if dtype != np.float64:
        raise _Corrupt(f"{what} has dtype {dtype}, expected float64")
    n = 1
    for d in shape:
        n *= int(d)
    if len(b) - f.tell() != n * 8:
        raise _Corrupt(f"{what}: {len(b) - f.tell()} data bytes for shape {tuple(shape)} (expected {n * 8})")
    return tuple(int(d) for d in shape), f.tell()


def _decode(b, shape: tuple[int, ...], what: str) -> np.ndarray:
    """A stored ``.npy`` blob as a float64 array of exactly ``shape`` (else :class:`_Corrupt`)."""
    got, _ = _npy_header(b, what)
    if got != shape:
        raise _Corrupt(f"{what} has shape {got}, the record says {shape}")
    try:
        return np.load(io.BytesIO(bytes(b)), allow_pickle=False)
    except Exception as e:
        raise _Corrupt(f"{what} does not decode ({type(e).__name__}: {e})") from None


def _check_shape(b, shape: tuple[int, ...], what: str) -> None:
    got, _ = _npy_header(b, what)
    if got != shape:
        raise _Corrupt(f"{what} has shape {got}, the record says {shape}")


def _raw_width(b) -> int:
    """The channel count of a stored ``raw`` blob (its second dimension)."""
    shape, _ = _npy_header(b, "raw")
    if len(shape) != 2:
        raise _Corrupt(f"raw has shape {shape}, expected (N, R)")
    return shape[1]


def _check_outcome(outcome) -> None:
    from .physics.valve import OUTCOMES

    if outcome is not None and outcome not in OUTCOMES:
        raise SeriesError(f"unknown outcome {outcome!r}; known: {', '.join(OUTCOMES)}")


def _names(raw, n_channels) -> tuple[str, ...]:
    try:
        names = json.loads(raw)
    except (TypeError, ValueError) as e:
        raise _Corrupt(f"channel_names is not JSON ({e})") from None
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
        raise _Corrupt("channel_names is not a list of strings")
    if len(names) != n_channels:
        raise _Corrupt(f"{len(names)} channel names for {n_channels} channels")
    return tuple(names)


def _meta(raw) -> dict:
    try:
        m = json.loads(raw)
    except (TypeError, ValueError) as e:
        raise _Corrupt(f"meta is not JSON ({e})") from None
    if not isinstance(m, dict):
        raise _Corrupt(f"meta is a JSON {type(m).__name__}, expected an object")
    return m


def _sizes(n, c) -> tuple[int, int]:
    if not isinstance(n, int) or not isinstance(c, int) or n < 1 or c < 1:
        raise _Corrupt(f"stored sizes {n!r} x {c!r} are not positive integers")
    return n, c


def content_hash(robot: str, task: str, label: str, channel_names, t: np.ndarray, q: np.ndarray) -> str:
    """sha256 (hex) of what makes an execution itself: robot, task, label, channel names and the float64
    little-endian bytes and shapes of ``t`` (N,) and ``q`` (N, C). Seeds, meta and ``ee`` are not part of it."""
    h = hashlib.sha256(b"ugm-execution/1")
    t = np.ascontiguousarray(t, dtype="<f8")
    q = np.ascontiguousarray(q, dtype="<f8")
    for part in (robot, task, label, json.dumps([str(n) for n in channel_names]), repr(t.shape), repr(q.shape)):
        b = str(part).encode()
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    h.update(t.tobytes())
    h.update(q.tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class RecordSummary:
    """One library row without its arrays (``event_time_s``: the physical event of a failure, seconds from the
    start; ``outcome``: the physics' kind of outcome, None when not known)."""

    id: int
    robot: str
    task: str
    label: str
    n_samples: int
    n_channels: int
    duration_s: float
    seed: int | None
    grow_index: int | None
    event_time_s: float | None
    misalignment_deg: float | None
    misalignment_cm: float | None
    representation: str = "joint"
    outcome: str | None = None
    placement: int | None = None
    plan_id: str | None = None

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
    event_time_s: float | None = None
    misalignment_deg: float | None = None
    misalignment_cm: float | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    representation: str = "joint"
    outcome: str | None = None
    placement: int | None = None
    plan_id: str | None = None
    raw: np.ndarray | None = None
    raw_channel_names: tuple[str, ...] | None = None

    @property
    def rate_hz(self) -> float | None:
        """The recording rate (median sample spacing), None with fewer than two samples."""
        return _rate(self.t)

    def raw_channels(self, names) -> np.ndarray:
        """Columns of ``raw`` by name (``(N, len(names))``); :class:`SeriesError` when absent."""
        if self.raw is None or self.raw_channel_names is None:
            raise SeriesError(f"record {self.id} has no recorded channels beside its {self.representation} series")
        missing = [n for n in names if n not in self.raw_channel_names]
        if missing:
            raise SeriesError(f"record {self.id} has no recorded channel {missing[0]!r}")
        return self.raw[:, [self.raw_channel_names.index(n) for n in names]]

    def to_trajectory(self) -> Trajectory:
        meta = dict(self.meta)
        meta.update(
            library_id=self.id,
            robot=self.robot,
            task=self.task,
            representation=self.representation,
            seed=self.seed,
            grow_index=self.grow_index,
            event_time_s=self.event_time_s,
            outcome=self.outcome,
            placement=self.placement,
            plan_id=self.plan_id,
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
            self.event_time_s,
            self.misalignment_deg,
            self.misalignment_cm,
            self.representation,
            self.outcome,
            self.placement,
            self.plan_id,
        )


def _rate(t) -> float | None:
    t = np.asarray(t, dtype=np.float64)
    if len(t) < 2:
        return None
    dt = float(np.median(np.diff(t)))
    return 1.0 / dt if dt > 0 else None


@dataclass(frozen=True)
class SkippedRecord:
    """A record a read left out (corrupt, or refused by the monitor's sample check): its id, robot, task and why."""

    id: int
    robot: str | None
    task: str | None
    reason: str

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class LibraryScan:
    """What one read returned: ``items`` (summaries or records, by id) and the ``skipped`` corrupt records."""

    items: tuple
    skipped: tuple[SkippedRecord, ...]


@dataclass(frozen=True)
class ImportResult:
    """What :meth:`Library.import_npz` did: ``added`` (path, new id) and ``already_stored`` (path, id of the
    stored execution) pairs, and ``ids``: every file's library id, new or already stored, in file order."""

    added: tuple[tuple[Path, int], ...]
    already_stored: tuple[tuple[Path, int], ...]
    ids: tuple[int, ...]


def _opt_float(v) -> float | None:
    return None if v is None else float(v)


class Library:
    """A trajectory library in one SQLite file (created when the path does not exist, unless ``create=False``).
    ``sensor_range`` bounds the wrist wrench channels of what :meth:`add` stores (:mod:`monitoring.limits`).

        ``skipped``: the corrupt records the last :meth:`list`, :meth:`records` or :meth:`export_npz` call left out
        (for single-threaded callers; threads sharing the object read :meth:`scan`'s result instead).
    """

    def __init__(self, path: str | Path, *, create: bool = True, sensor_range: SensorRange = SensorRange()):
        self.path = Path(path)
        self.sensor_range = sensor_range
        self.skipped: tuple[SkippedRecord, ...] = ()
        if self.path.is_dir():
            raise LibraryError(f"{self.path}: is a folder, not a library file")
        if not self.path.parent.is_dir():
            raise LibraryError(f"{self.path}: the folder {self.path.parent} does not exist")
        if not self.path.exists():
            if not create:
                raise LibraryError(f"{self.path}: no such library file")
            self._create()
        self._check_file()
        self._lock = threading.RLock()
        try:
            uri = self.path.resolve().as_uri() + "?mode=rw"  # never creates: the file was checked above
            self._conn = sqlite3.connect(uri, uri=True, check_same_thread=False, timeout=30.0, isolation_level=None)
        except sqlite3.Error as e:
            raise LibraryError(f"{self.path}: cannot open the library ({e})") from None
        try:
            self._init()
        except (sqlite3.DatabaseError, UnicodeDecodeError) as e:  # a damaged file's text does not decode either
            self._conn.close()
            raise LibraryError(f"{self.path}: not a usable library ({type(e).__name__}: {e})") from None
        except BaseException:
            self._conn.close()
            raise

    # ------------------------------------------------------------------ setup
    def _create(self) -> None:
        """Build an empty library under a temporary name in the same folder, then link it to ``path``: the path
        is either absent or a complete library, and a file another process created meanwhile is never replaced."""
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.{threading.get_ident()}.creating")
        for suffix in ("", "-wal", "-shm", "-journal"):
            Path(str(tmp) + suffix).unlink(missing_ok=True)
        try:
            conn = sqlite3.connect(tmp, isolation_level=None)
            try:
                conn.execute("PRAGMA journal_mode=WAL")
                conn.execute("PRAGMA synchronous=FULL")
                conn.execute("BEGIN IMMEDIATE")
                for stmt in filter(str.strip, _SCHEMA.split(";")):
                    conn.execute(stmt)
                conn.execute(f"PRAGMA application_id={APPLICATION_ID}")
                conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                conn.execute("COMMIT")
            finally:
                conn.close()  # the last connection checkpoints the WAL into the file
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
            try:
                os.link(tmp, self.path)
            except FileExistsError:
                pass  # another process created it first: open theirs (checked like any existing file)
            except OSError as e:
                if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
                    raise
                # A filesystem without hard links: a rename, checked just before (a narrow race, not a lost file).
                if not self.path.exists():
                    os.replace(tmp, self.path)
            _fsync_dir(self.path.parent)
        except (OSError, sqlite3.Error) as e:
            raise LibraryError(f"{self.path}: cannot create the library ({e})") from None
        finally:
            for suffix in ("", "-wal", "-shm", "-journal"):
                Path(str(tmp) + suffix).unlink(missing_ok=True)

    def _check_file(self) -> None:
        """An existing file must be an SQLite database; anything else is refused before SQLite touches it."""
        try:
            with open(self.path, "rb") as f:
                head = f.read(len(_SQLITE_MAGIC))
        except OSError as e:
            raise LibraryError(f"{self.path}: cannot read the library file ({e.strerror})") from None
        if not head:
            raise LibraryError(
                f"{self.path}: an empty (0-byte) file, not a ugm library; it is left as it is "
                "(delete it, or give a path that does not exist, to start a new library)"
            )
        if head != _SQLITE_MAGIC:
            raise LibraryError(f"{self.path}: not an SQLite file, so not a ugm trajectory library; it is left as it is")

    def _init(self) -> None:
        c = self._conn
        app_id = c.execute("PRAGMA application_id").fetchone()[0]
        if app_id != APPLICATION_ID:
            raise LibraryError(
                f"{self.path}: an SQLite file, but not a ugm trajectory library (application id {app_id:#x}); "
                "it is left as it is"
            )
        version = c.execute("PRAGMA user_version").fetchone()[0]
        if version not in (1, 2, SCHEMA_VERSION):
            raise LibraryError(
                f"{self.path}: library schema version {version}; this ugm reads versions 1 to {SCHEMA_VERSION}"
            )
        c.execute("PRAGMA journal_mode=WAL")
        # FULL: a committed transaction is synced to disk before COMMIT returns (NORMAL may lose the last ones on
        # a power loss in WAL mode); its cost is measured in docs/monitoring.md.
        c.execute("PRAGMA synchronous=FULL")
        c.execute("PRAGMA foreign_keys=ON")
        ok = c.execute("PRAGMA quick_check").fetchone()[0]
        if ok != "ok":
            raise LibraryError(f"{self.path}: failed the SQLite integrity check ({ok})")
        self._check_tables(_TABLES if version == SCHEMA_VERSION else ("executions", "plans"))
        if version < SCHEMA_VERSION:
            self._migrate()
        cols = {r[1] for r in c.execute("PRAGMA table_info(executions)")}
        for need in ("content_hash", "representation", "raw"):
            if need not in cols:
                raise LibraryError(f"{self.path}: schema version {SCHEMA_VERSION} but no executions.{need} column")

    def _check_tables(self, names=_TABLES) -> None:
        tables = {r[0] for r in self._conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        missing = [t for t in names if t not in tables]
        if missing:
            raise LibraryError(
                f"{self.path}: a ugm library without its {' and '.join(repr(t) for t in missing)} "
                f"table{'s' if len(missing) > 1 else ''} (damaged); restore it from a backup"
            )

    def _migrate(self) -> None:
        """Versions 1 and 2 -> 3 in one transaction: a failure part way leaves the file as it was."""
        with self._tx() as c:
            version = c.execute("PRAGMA user_version").fetchone()[0]
            if version == SCHEMA_VERSION:
                return  # another process migrated it while we waited for the write lock
            if version == 1:
                self._v1_to_v2(c)
            self._v2_to_v3(c)
            c.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    @staticmethod
    def _v2_to_v3(c: sqlite3.Connection) -> None:
        """Version 2 -> 3: the executions table rebuilt with the new columns (the grow-index key gains the
        representation, which SQLite cannot alter in place), every row copied as representation ``joint`` with
        its ids and its ``slip_time_s`` as ``event_time_s``; the id sequence kept; the ``grows`` and ``fits``
        tables added."""
        seq = c.execute("SELECT seq FROM sqlite_sequence WHERE name='executions'").fetchone()
        c.execute(_EXECUTIONS.format(name="executions_v3"))
        c.execute(f"INSERT INTO executions_v3 ({_V3_FROM_V2}) SELECT {_V2_COLUMNS} FROM executions")
        c.execute("DROP TABLE executions")
        c.execute("ALTER TABLE executions_v3 RENAME TO executions")
        for stmt in filter(str.strip, (_INDEXES + ";" + _V3_TABLES).split(";")):
            c.execute(stmt)
        if seq is not None:
            c.execute("UPDATE sqlite_sequence SET seq=MAX(seq, ?) WHERE name='executions'", (int(seq[0]),))

    @staticmethod
    def _v1_to_v2(c: sqlite3.Connection) -> None:
        """Version 1 -> 2: add ``content_hash`` and fill it for every readable row (a later duplicate of an earlier
        row keeps NULL: both stay stored); its UNIQUE index comes with the version-3 table."""
        c.execute("ALTER TABLE executions ADD COLUMN content_hash TEXT")
        seen: set[str] = set()
        rows = c.execute(
            "SELECT id, robot, task, label, n_samples, n_channels, channel_names, t, q FROM executions ORDER BY id"
        ).fetchall()
        for id_, robot, task, label, n, ch, names, t, q in rows:
            try:
                n, ch = _sizes(n, ch)
                h = content_hash(robot, task, label, _names(names, ch), _decode(t, (n,), "t"), _decode(q, (n, ch), "q"))
            except _Corrupt:
                continue  # unreadable: no hash; reads skip it as corrupt
            if h in seen:
                continue
            seen.add(h)
            c.execute("UPDATE executions SET content_hash=? WHERE id=?", (h, id_))

    class _Tx:
        def __init__(self, lib: Library):
            self.lib = lib

        def __enter__(self):
            self.lib._lock.acquire()
            try:
                self.lib._conn.execute("BEGIN IMMEDIATE")
            except BaseException:
                self.lib._lock.release()
                raise
            return self.lib._conn

        def __exit__(self, et, ev, tb):
            try:
                self.lib._conn.execute("COMMIT" if et is None else "ROLLBACK")
            finally:
                self.lib._lock.release()
            return False

    def _tx(self) -> Library._Tx:
        return Library._Tx(self)

    @contextlib.contextmanager
    def _sql(self) -> Iterator[sqlite3.Connection]:
        """The connection under the lock; SQLite errors (a table dropped under us, a damaged page) become a
        :class:`LibraryError` naming the file."""
        with self._lock:
            try:
                yield self._conn
            except sqlite3.IntegrityError:
                raise
            except sqlite3.Error as e:
                raise self._sql_error(e) from None

    def _sql_error(self, e: sqlite3.Error) -> LibraryError:
        msg = str(e)
        if msg.startswith("no such table"):
            return LibraryError(
                f"{self.path}: a ugm library without its '{msg.split(':')[-1].strip()}' table (damaged); "
                "restore it from a backup"
            )
        return LibraryError(f"{self.path}: the library cannot be read ({type(e).__name__}: {msg})")

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> Library:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def integrity_check(self) -> None:
        """Full ``PRAGMA integrity_check`` plus a check that every record's arrays and JSON decode with the stored
        sizes. Raises :class:`LibraryError` naming the first problem."""
        with self._sql() as c:
            res = [r[0] for r in c.execute("PRAGMA integrity_check")]
            if res != ["ok"]:
                raise LibraryError(f"{self.path}: integrity check failed: {'; '.join(res[:5])}")
            rows = c.execute(f"SELECT {self._FULL} FROM executions ORDER BY id").fetchall()
        for row in rows:
            self._record(row)  # CorruptRecordError (a LibraryError) names the record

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
        event_time_s: float | None = None,
        misalignment_deg: float | None = None,
        misalignment_cm: float | None = None,
        ee: np.ndarray | None = None,
        meta: dict[str, Any] | None = None,
        representation: str = "joint",
        outcome: str | None = None,
        placement: int | None = None,
        plan_id: str | None = None,
        raw: np.ndarray | None = None,
        raw_channel_names=None,
    ) -> int:
        """Store one execution in one transaction and return its id. ``label`` defaults to ``traj.label``;
        ``traj.q`` holds the ``representation``'s channels; ``raw`` (N, R) the recorded channels it was made
        from, named ``raw_channel_names``.

        Raises :class:`monitoring.errors.SampleError` for a sample the limits refuse (:mod:`monitoring.limits`:
        non-finite, a joint 0.5 rad beyond its URDF limits, a wrench beyond the sensor's range, a gripper width
        beyond the hand's stroke...), :class:`SeriesError` for other unusable arrays or an unknown representation
        or outcome, :class:`DuplicateRecordError` (with ``existing_id``) when the same execution
        (:func:`content_hash`) is already stored, and :class:`LibraryError` when ``(robot, task, representation,
        grow_index)`` is taken by another one.
        """
        from .representation import check_representation

        label = label if label is not None else traj.label
        if not label:
            raise SeriesError("a library execution needs a label (e.g. success or failure)")
        if not robot or not task:
            raise SeriesError("a library execution needs a robot and a task name")
        check_representation(representation)
        _check_outcome(outcome)
        q, t, ee, raw, raw_names = self._checked_arrays(traj, robot, task, ee, raw, raw_channel_names)
        m = dict(traj.meta)
        m.update(meta or {})
        h = content_hash(robot, task, label, traj.joint_names, t, q)
        row = (
            robot,
            task,
            representation,
            grow_index,
            seed,
            label,
            outcome,
            _opt_float(event_time_s),
            _opt_float(misalignment_deg),
            _opt_float(misalignment_cm),
            None if placement is None else int(placement),
            plan_id,
            len(t),
            q.shape[1],
            json.dumps(list(traj.joint_names)),
            _to_blob(t),
            _to_blob(q),
            None if ee is None else _to_blob(ee),
            None if raw is None else _to_blob(raw),
            None if raw_names is None else json.dumps(list(raw_names)),
            json.dumps(m, default=_json_default),
            time.time(),
            h,
        )
        return self._insert(row, h, f"{robot}/{task} '{label}'", (robot, task, representation, grow_index))

    def _checked_arrays(self, traj: Trajectory, robot: str, task: str, ee, raw, raw_channel_names) -> tuple:
        """``(q, t, ee, raw, raw_names)`` of one execution to add, every array checked (see :meth:`add`)."""
        what = f"execution {robot}/{task}"
        sample_limits(robot, traj.joint_names, self.sensor_range).check(traj.q, traj.t, what=what)
        q = check_series(traj.q, min_length=1, what=f"{what} q")
        t = check_times(traj.t, len(q), what=f"{what} t")
        if ee is not None:
            ee = np.asarray(ee, dtype=np.float64)
            if ee.shape != (len(t), 7) or not np.all(np.isfinite(ee)):
                raise SeriesError(f"execution ee must be a finite ({len(t)}, 7) array, got {ee.shape}")
        raw_names = None
        if raw is not None:
            raw = np.asarray(raw, dtype=np.float64)
            raw_names = tuple(str(n) for n in (raw_channel_names or ()))
            if raw.ndim != 2 or raw.shape[0] != len(t) or raw.shape[1] != len(raw_names):
                raise SeriesError(
                    f"{what}: raw must be ({len(t)}, {len(raw_names)}) for its {len(raw_names)} channel names, "
                    f"got {raw.shape}"
                )
            sample_limits(robot, raw_names, self.sensor_range).check(raw, t, what=f"{what} recorded channels")
        return q, t, ee, raw, raw_names

    def _insert(self, row: tuple, h: str, what: str, key: tuple) -> int:
        """Insert one checked row (content hash ``h``) in one transaction; ``key`` is its ``(robot, task,
        representation, grow_index)`` (see :meth:`add` for the errors)."""
        try:
            with self._sql(), self._tx() as c:
                old = c.execute("SELECT id FROM executions WHERE content_hash=?", (h,)).fetchone()
                if old is not None:
                    raise DuplicateRecordError(
                        f"{self.path}: this {what} execution is already stored as record {old[0]}", int(old[0])
                    )
                cur = c.execute(
                    f"INSERT INTO executions ({self._INSERT}) VALUES ({', '.join('?' * len(row))})",
                    row,
                )
                return int(cur.lastrowid)
        except sqlite3.IntegrityError:
            robot, task, representation, grow_index = key
            with self._sql() as c:
                old = c.execute(
                    "SELECT id FROM executions WHERE robot=? AND task=? AND representation=? AND grow_index=?",
                    key,
                ).fetchone()
            other = f" by record {old[0]}" if old else ""
            raise LibraryError(
                f"{self.path}: {robot}/{task} ({representation}) execution #{grow_index} is already stored{other} "
                "(other content)"
            ) from None

    # ------------------------------------------------------------------ reading
    _INSERT = (
        "robot, task, representation, grow_index, seed, label, outcome, event_time_s, misalignment_deg,"
        " misalignment_cm, placement, plan_id, n_samples, n_channels, channel_names, t, q, ee, raw, raw_channel_names,"
        " meta, created_unix_s, content_hash"
    )
    _SUMMARY = (
        "id, robot, task, label, n_samples, n_channels, t, seed, grow_index, event_time_s, misalignment_deg,"
        " misalignment_cm, channel_names, q, ee, meta, representation, outcome, placement, plan_id, raw,"
        " raw_channel_names"
    )
    _FULL = (
        "id, robot, task, grow_index, seed, label, event_time_s, misalignment_deg, misalignment_cm, n_samples,"
        " n_channels, channel_names, t, q, ee, meta, representation, outcome, placement, plan_id, raw,"
        " raw_channel_names"
    )

    def scan(
        self,
        robot: str | None = None,
        task: str | None = None,
        *,
        arrays: bool = False,
        representation: str | None = None,
    ) -> LibraryScan:
        """The readable executions (optionally of one robot / task / representation), by id:
        :class:`RecordSummary` items, or :class:`LibraryRecord` with ``arrays=True``; every corrupt record is left
        out and listed in ``skipped``. A summary checks the same things as a full read (array headers, data
        lengths, JSON) without decoding ``q``, so both skip the same records."""
        where, args = self._where(robot, task, representation)
        cols = self._FULL if arrays else self._SUMMARY
        with self._sql() as c:
            rows = c.execute(f"SELECT {cols} FROM executions{where} ORDER BY id", args).fetchall()
        items, skipped = [], []
        for r in rows:
            try:
                items.append(self._record(r) if arrays else self._summary(r))
            except CorruptRecordError as e:
                skipped.append(SkippedRecord(int(r[0]), _opt_str(r[1]), _opt_str(r[2]), e.reason))
        return LibraryScan(tuple(items), tuple(skipped))

    def list(
        self, robot: str | None = None, task: str | None = None, *, representation: str | None = None
    ) -> list[RecordSummary]:
        """Summaries of the readable executions (optionally of one robot / task / representation), by id (see
        :meth:`scan`)."""
        s = self.scan(robot, task, representation=representation)
        self.skipped = s.skipped
        return list(s.items)

    def records(
        self, robot: str | None = None, task: str | None = None, *, representation: str | None = None
    ) -> list[LibraryRecord]:
        """All readable executions with their arrays (optionally of one robot / task / representation), by id
        (see :meth:`scan`)."""
        s = self.scan(robot, task, arrays=True, representation=representation)
        self.skipped = s.skipped
        return list(s.items)

    def count(self, robot: str | None = None, task: str | None = None, *, representation: str | None = None) -> int:
        """Stored rows (corrupt ones included) of one robot / task / representation or all."""
        where, args = self._where(robot, task, representation)
        with self._sql() as c:
            return int(c.execute(f"SELECT COUNT(*) FROM executions{where}", args).fetchone()[0])

    def representations(self, robot: str, task: str) -> dict[str, int]:
        """How many rows of ``robot``/``task`` each representation has."""
        with self._sql() as c:
            rows = c.execute(
                "SELECT representation, COUNT(*) FROM executions WHERE robot=? AND task=? GROUP BY representation",
                (robot, task),
            ).fetchall()
        return {str(r): int(n) for r, n in rows}

    def grow_indices(self, robot: str, task: str, *, representation: str = "joint") -> set[int]:
        """The ``grow_index`` values already stored for this robot, task and representation."""
        with self._sql() as c:
            rows = c.execute(
                "SELECT grow_index FROM executions WHERE robot=? AND task=? AND representation=?"
                " AND grow_index IS NOT NULL",
                (robot, task, representation),
            ).fetchall()
        return {int(r[0]) for r in rows}

    def digest(self, robot: str, task: str, representation: str) -> str:
        """sha256 (hex) of the content hashes of every ``robot``/``task``/``representation`` row, in id order:
        the library's version for that key (it changes with every execution added or removed)."""
        with self._sql() as c:
            rows = c.execute(
                "SELECT id, content_hash FROM executions WHERE robot=? AND task=? AND representation=? ORDER BY id",
                (robot, task, representation),
            ).fetchall()
        h = hashlib.sha256(b"ugm-library-digest/1")
        for id_, ch in rows:
            h.update(f"{id_}:{ch}\n".encode())
        return h.hexdigest()

    # ------------------------------------------------------------------ tuned fits and grow specs
    def get_fit(self, robot: str, task: str, representation: str, digest: str) -> dict | None:
        """A cached fit (what :func:`monitoring.tuning.tune` chose) for this library version, or None (also when
        it does not decode: the caller fits again and replaces it)."""
        with self._sql() as c:
            r = c.execute(
                "SELECT fit FROM fits WHERE robot=? AND task=? AND representation=? AND digest=?",
                (robot, task, representation, digest),
            ).fetchone()
        if r is None:
            return None
        try:
            fit = json.loads(r[0])
        except (TypeError, ValueError):
            return None
        return fit if isinstance(fit, dict) else None

    def put_fit(self, robot: str, task: str, representation: str, digest: str, fit: dict) -> None:
        """Cache ``fit`` for this library version (older versions' fits of the key are dropped)."""
        with self._sql(), self._tx() as c:
            c.execute(
                "DELETE FROM fits WHERE robot=? AND task=? AND representation=? AND digest!=?",
                (robot, task, representation, digest),
            )
            c.execute(
                "INSERT OR REPLACE INTO fits (robot, task, representation, digest, fit, created_unix_s)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                (robot, task, representation, digest, json.dumps(fit, default=_json_default), time.time()),
            )

    def grow_spec(self, robot: str, task: str, representation: str) -> dict | None:
        """How ``robot``/``task``/``representation`` was grown (seed, placements, ranges), None if never."""
        with self._sql() as c:
            r = c.execute(
                "SELECT spec FROM grows WHERE robot=? AND task=? AND representation=?", (robot, task, representation)
            ).fetchone()
        if r is None:
            return None
        try:
            spec = json.loads(r[0])
        except (TypeError, ValueError) as e:
            raise LibraryError(f"{self.path}: the grow record of {robot}/{task} is not JSON ({e})") from None
        return spec if isinstance(spec, dict) else None

    def check_grow_spec(self, robot: str, task: str, representation: str, spec: dict, *, record: bool = False) -> None:
        """Refuse (:class:`LibraryError` naming the difference) growing ``robot``/``task``/``representation``
        with a ``spec`` other than the one it was grown with; with ``record``, store ``spec`` when none is."""
        stored = self.grow_spec(robot, task, representation)
        if stored is not None:
            diffs = [f"{k} {stored.get(k)!r} (asked {v!r})" for k, v in spec.items() if stored.get(k) != v]
            if diffs:
                raise LibraryError(
                    f"{self.path}: {robot}/{task} was grown with other settings: {'; '.join(diffs)}; grow into "
                    "another library file, or ask for the same settings"
                )
            return
        if record:
            with self._sql(), self._tx() as c:
                c.execute(
                    "INSERT OR REPLACE INTO grows (robot, task, representation, spec) VALUES (?, ?, ?, ?)",
                    (robot, task, representation, json.dumps(spec, default=_json_default, sort_keys=True)),
                )

    def get(self, id: int) -> LibraryRecord:
        """One execution; :class:`UnknownRecordError` when absent, :class:`CorruptRecordError` when unreadable."""
        with self._sql() as c:
            r = c.execute(f"SELECT {self._FULL} FROM executions WHERE id=?", (int(id),)).fetchone()
        if r is None:
            raise UnknownRecordError(f"{self.path}: no execution with id {id}")
        return self._record(r)

    @staticmethod
    def _where(robot, task, representation=None) -> tuple[str, tuple]:
        conds, args = [], []
        for col, v in (("robot", robot), ("task", task), ("representation", representation)):
            if v is not None:
                conds.append(f"{col}=?")
                args.append(v)
        return (" WHERE " + " AND ".join(conds) if conds else ""), tuple(args)

    def _corrupt(self, id_, reason: str) -> CorruptRecordError:
        return CorruptRecordError(f"{self.path}: record {id_} is corrupt: {reason}", reason=reason)

    def _summary(self, r) -> RecordSummary:
        (id_, robot, task, label, n, c, t, seed, grow_index, ev, mis_deg, mis_cm, names, q, ee, meta) = r[:16]
        rep, outcome, placement, plan_id, raw, raw_names = r[16:]
        try:
            _text(robot, task, label, rep)
            n, c = _sizes(n, c)
            _names(names, c)
            _meta(meta)
            t = _decode(t, (n,), "t")
            _check_shape(q, (n, c), "q")
            if ee is not None:
                _check_shape(ee, (n, 7), "ee")
            if raw is not None:
                rn = _names(raw_names, _raw_width(raw))
                _check_shape(raw, (n, len(rn)), "raw")
        except _Corrupt as e:
            raise self._corrupt(id_, str(e)) from None
        return RecordSummary(
            id_,
            robot,
            task,
            label,
            n,
            c,
            float(t[-1] - t[0]),
            seed,
            grow_index,
            ev,
            mis_deg,
            mis_cm,
            rep,
            outcome,
            placement,
            plan_id,
        )

    def _record(self, r) -> LibraryRecord:
        (id_, robot, task, grow_index, seed, label, ev, mis_deg, mis_cm, n, c, names, t, q, ee, meta) = r[:16]
        rep, outcome, placement, plan_id, raw, raw_names = r[16:]
        try:
            _text(robot, task, label, rep)
            n, c = _sizes(n, c)
            names = _names(names, c)
            meta = _meta(meta)
            t = _decode(t, (n,), "t")
            q = _decode(q, (n, c), "q")
            ee = None if ee is None else _decode(ee, (n, 7), "ee")
            if raw is not None:
                raw_names = _names(raw_names, _raw_width(raw))
                raw = _decode(raw, (n, len(raw_names)), "raw")
        except _Corrupt as e:
            raise self._corrupt(id_, str(e)) from None
        return LibraryRecord(
            id_,
            robot,
            task,
            label,
            t,
            q,
            names,
            ee,
            seed,
            grow_index,
            ev,
            mis_deg,
            mis_cm,
            meta,
            rep,
            outcome,
            placement,
            plan_id,
            raw,
            raw_names if raw is not None else None,
        )

    # ------------------------------------------------------------------ plan cache
    def get_plan(self, key: str) -> dict | None:
        """A cached plan (``Plan.to_dict()`` form plus its meta) by key, or None (also when it does not decode:
        the caller plans again and overwrites it)."""
        with self._sql() as c:
            r = c.execute("SELECT plan FROM plans WHERE key=?", (key,)).fetchone()
        if r is None:
            return None
        try:
            plan = json.loads(r[0])
        except (TypeError, ValueError):
            return None
        return plan if isinstance(plan, dict) else None

    def put_plan(self, key: str, plan: dict) -> None:
        with self._sql(), self._tx() as c:
            c.execute(
                "INSERT OR REPLACE INTO plans (key, plan, created_unix_s) VALUES (?, ?, ?)",
                (key, json.dumps(plan, default=_json_default), time.time()),
            )

    # ------------------------------------------------------------------ NPZ import / export
    def export_npz(self, out_dir: str | Path, *, robot: str | None = None, task: str | None = None) -> list[Path]:
        """Write every readable record as ``<out_dir>/<id>_<robot>_<task>_<label>.npz`` (our NPZ trajectory
        format, atomic writes; the end-effector poses, when stored, go in ``meta["ee"]``). Returns the paths;
        corrupt records are left out (``self.skipped``)."""
        from datasets import save_trajectory

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        s = self.scan(robot, task, arrays=True)
        self.skipped = s.skipped
        paths = []
        for rec in s.items:
            traj = rec.to_trajectory()
            extra = {}
            if rec.ee is not None:
                extra["ee"] = rec.ee.tolist()
            if rec.raw is not None:
                extra.update(raw=rec.raw.tolist(), raw_channel_names=list(rec.raw_channel_names))
            if extra:
                traj = Trajectory(traj.t, traj.q, traj.joint_names, traj.label, {**traj.meta, **extra})
            name = f"{rec.id:06d}_{rec.robot}_{rec.task}_{rec.representation}_{rec.label}.npz"
            paths.append(save_trajectory(out / name, traj))
        return paths

    def import_npz(
        self, paths: Iterable[str | Path], *, robot: str | None = None, task: str | None = None
    ) -> ImportResult:
        """Add NPZ trajectories (as exported, or any with a label); robot/task from the arguments or ``meta``.

        Idempotent: a file whose execution is already stored (same :func:`content_hash`) is skipped and reported
        in ``already_stored``, so an import interrupted part-way can be re-run. Each file is one transaction; a
        file that cannot be stored (unreadable, a sample the limits refuse, a grow index taken by another
        execution) stops the import with an error naming it, after the files before it.
        """
        from datasets import load_trajectory

        added: list[tuple[Path, int]] = []
        already: list[tuple[Path, int]] = []
        ids: list[int] = []
        for p in paths:
            p = Path(p)
            try:
                tr = load_trajectory(p)
                m = dict(tr.meta)
                r = robot or m.pop("robot", None)
                k = task or m.pop("task", None)
                if not r or not k:
                    raise SeriesError("no robot/task in its meta; pass robot= and task=")
                ee = m.pop("ee", None)
                raw = m.pop("raw", None)
                for key in ("library_id", "robot", "task"):
                    m.pop(key, None)
                ev = m.pop("event_time_s", None)
                slip = m.pop("slip_time", None)  # the event's name in files written by schema-2 libraries
                i = self.add(
                    Trajectory(tr.t, tr.q, tr.joint_names, tr.label, {}),
                    robot=str(r),
                    task=str(k),
                    label=tr.label,
                    seed=m.pop("seed", None),
                    grow_index=m.pop("grow_index", None),
                    event_time_s=ev if ev is not None else slip,
                    misalignment_deg=m.pop("misalignment_deg", None),
                    misalignment_cm=m.pop("misalignment_cm", None),
                    ee=None if ee is None else np.asarray(ee),
                    meta=m,
                    representation=str(m.pop("representation", "joint")),
                    outcome=m.pop("outcome", None),
                    placement=m.pop("placement", None),
                    plan_id=m.pop("plan_id", None),
                    raw=None if raw is None else np.asarray(raw, dtype=np.float64),
                    raw_channel_names=m.pop("raw_channel_names", None),
                )
                added.append((p, i))
                ids.append(i)
            except DuplicateRecordError as e:
                already.append((p, e.existing_id))
                ids.append(e.existing_id)
            except MonitoringError as e:
                msg = str(e) if str(e).startswith(str(p)) else f"{p}: {e}"
                if added or already:
                    msg += f" (import stopped here; {len(added)} added and {len(already)} already stored before it)"
                raise _with_message(e, msg) from None
        return ImportResult(tuple(added), tuple(already), tuple(ids))


def _with_message(e: ValueError, msg: str) -> ValueError:
    """The same error type with a message that names the file (a LibraryError when the type cannot be rebuilt)."""
    try:
        return type(e)(msg)
    except Exception:
        return LibraryError(msg)


def _text(*vals) -> None:
    for v in vals:
        if not isinstance(v, str):
            raise _Corrupt(f"a text field holds {type(v).__name__}")


def _opt_str(v) -> str | None:
    return v if isinstance(v, str) else None


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems cannot sync a directory; the file itself is synced
    finally:
        os.close(fd)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
