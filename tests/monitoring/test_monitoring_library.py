"""The SQLite trajectory library: round trips, one transaction per record, schema and integrity checks, NPZ."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from datasets import Trajectory
from monitoring.errors import LibraryError, SeriesError, UnknownRecordError
from monitoring.library import SCHEMA_VERSION, Library

NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))


def traj(rng, n=50, label="success"):
    return Trajectory(np.arange(n) * 0.02, rng.normal(size=(n, 7)), NAMES, label, {"note": "x"})


def test_round_trip_exact_and_persistent(tmp_path, rng):
    db = tmp_path / "lib.db"
    tr = traj(rng)
    ee = rng.normal(size=(50, 7))
    with Library(db) as lib:
        i = lib.add(
            tr,
            robot="panda",
            task="valve",
            seed=42,
            grow_index=0,
            slip_time_s=0.5,
            misalignment_deg=3.0,
            misalignment_cm=1.2,
            ee=ee,
        )
        j = lib.add(traj(rng, 30, "failure"), robot="panda", task="valve", grow_index=1)
        lib.add(traj(rng, 10), robot="ur5", task="valve")
    with Library(db, create=False) as lib:
        rec = lib.get(i)
        np.testing.assert_array_equal(rec.t, tr.t)
        np.testing.assert_array_equal(rec.q, tr.q)
        np.testing.assert_array_equal(rec.ee, ee)
        assert rec.channel_names == NAMES and rec.label == "success" and rec.seed == 42
        assert rec.slip_time_s == 0.5 and rec.misalignment_cm == 1.2 and rec.meta == {"note": "x"}
        assert [s.id for s in lib.list("panda", "valve")] == [i, j]
        assert lib.count() == 3 and lib.grow_indices("panda", "valve") == {0, 1}
        lib.integrity_check()
        mode = lib._conn.execute("PRAGMA journal_mode").fetchone()[0]
        assert mode == "wal"
        with pytest.raises(UnknownRecordError, match="no execution with id 999"):
            lib.get(999)


def test_duplicate_grow_index_and_bad_records_leave_nothing_behind(tmp_path, rng):
    with Library(tmp_path / "lib.db") as lib:
        lib.add(traj(rng), robot="panda", task="valve", grow_index=3)
        with pytest.raises(LibraryError, match="already stored"):
            lib.add(traj(rng), robot="panda", task="valve", grow_index=3)
        with pytest.raises(SeriesError, match="ee"):
            lib.add(traj(rng), robot="panda", task="valve", ee=np.zeros((3, 7)))
        with pytest.raises(SeriesError, match="label"):
            lib.add(Trajectory(np.arange(3.0), np.zeros((3, 7)), NAMES), robot="panda", task="valve")
        assert lib.count() == 1


def test_refuses_files_that_are_not_libraries(tmp_path):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"definitely not sqlite" * 100)
    with pytest.raises(LibraryError, match="not a usable library"):
        Library(junk)
    other = tmp_path / "other.db"
    c = sqlite3.connect(other)
    c.execute("CREATE TABLE t (x)")
    c.commit()
    c.close()
    with pytest.raises(LibraryError, match="not a ugm trajectory library"):
        Library(other)
    with pytest.raises(LibraryError, match="no such library"):
        Library(tmp_path / "missing.db", create=False)


def test_schema_version_is_checked(tmp_path, rng):
    db = tmp_path / "lib.db"
    Library(db).close()
    c = sqlite3.connect(db)
    c.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    c.commit()
    c.close()
    with pytest.raises(LibraryError, match="schema version"):
        Library(db)


def test_integrity_check_catches_a_corrupted_array(tmp_path, rng):
    db = tmp_path / "lib.db"
    with Library(db) as lib:
        i = lib.add(traj(rng), robot="panda", task="valve")
        lib._conn.execute("UPDATE executions SET n_samples = 7 WHERE id = ?", (i,))
        with pytest.raises(LibraryError, match=f"record {i}"):
            lib.integrity_check()


def test_npz_export_import_round_trip(tmp_path, rng):
    with Library(tmp_path / "a.db") as a:
        ids = [
            a.add(
                traj(rng, label=lab),
                robot="panda",
                task="valve",
                seed=s,
                grow_index=s,
                slip_time_s=st,
                ee=rng.normal(size=(50, 7)),
            )
            for s, (lab, st) in enumerate([("success", None), ("failure", 0.7)])
        ]
        paths = a.export_npz(tmp_path / "npz")
        recs_a = [a.get(i) for i in ids]
    assert len(paths) == 2 and all(p.suffix == ".npz" for p in paths)
    with Library(tmp_path / "b.db") as b:
        new = b.import_npz(paths)
        for i, ra in zip(new, recs_a):
            rb = b.get(i)
            np.testing.assert_array_equal(rb.q, ra.q)
            np.testing.assert_array_equal(rb.ee, ra.ee)
            assert (rb.label, rb.robot, rb.task, rb.seed, rb.slip_time_s) == (
                ra.label,
                ra.robot,
                ra.task,
                ra.seed,
                ra.slip_time_s,
            )
