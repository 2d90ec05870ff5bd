"""The SQLite trajectory library: round trips, one transaction per record, schema and integrity checks, NPZ."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from datasets import Trajectory
from monitoring.errors import LibraryError, SeriesError, UnknownRecordError
from monitoring.library import SCHEMA_VERSION, Library

NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
#: The Panda's home configuration (rad): random executions around it stay within its joint limits.
HOME = np.array([0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])


def traj(rng, n=50, label="success"):
    return Trajectory(np.arange(n) * 0.02, HOME + 0.1 * rng.normal(size=(n, 7)), NAMES, label, {"note": "x"})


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
            event_time_s=0.5,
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
        assert rec.event_time_s == 0.5 and rec.misalignment_cm == 1.2 and rec.meta == {"note": "x"}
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
    with pytest.raises(LibraryError, match="not an SQLite file"):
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
                event_time_s=st,
                ee=rng.normal(size=(50, 7)),
            )
            for s, (lab, st) in enumerate([("success", None), ("failure", 0.7)])
        ]
        paths = a.export_npz(tmp_path / "npz")
        recs_a = [a.get(i) for i in ids]
    assert len(paths) == 2 and all(p.suffix == ".npz" for p in paths)
    with Library(tmp_path / "b.db") as b:
        new = b.import_npz(paths).ids
        for i, ra in zip(new, recs_a):
            rb = b.get(i)
            np.testing.assert_array_equal(rb.q, ra.q)
            np.testing.assert_array_equal(rb.ee, ra.ee)
            assert (rb.label, rb.robot, rb.task, rb.seed, rb.event_time_s) == (
                ra.label,
                ra.robot,
                ra.task,
                ra.seed,
                ra.event_time_s,
            )


def _corrupt(db, rng):
    """A library of 6 records, 4 of them damaged in a different way each; returns (good ids, {bad id: what})."""
    with Library(db) as lib:
        ids = [lib.add(traj(rng), robot="panda", task="valve") for _ in range(6)]
    bad = {
        ids[1]: ("UPDATE executions SET q = x'00112233' WHERE id = ?", "q"),
        ids[2]: ("UPDATE executions SET n_samples = 49 WHERE id = ?", "shape"),
        ids[3]: ("UPDATE executions SET meta = '{not json' WHERE id = ?", "meta"),
        ids[4]: ("UPDATE executions SET channel_names = '[\"a\"]' WHERE id = ?", "channel"),
    }
    c = sqlite3.connect(db)
    for i, (sql, _) in bad.items():
        c.execute(sql, (i,))
    c.commit()
    c.close()
    return [ids[0], ids[5]], {i: what for i, (_, what) in bad.items()}


def test_corrupt_records_are_skipped_and_counted_by_list_records_and_export(tmp_path, rng):
    from monitoring.errors import CorruptRecordError

    db = tmp_path / "lib.db"
    good, bad = _corrupt(db, rng)
    with Library(db, create=False) as lib:
        assert [s.id for s in lib.list()] == good
        assert sorted(k.id for k in lib.skipped) == sorted(bad)
        for k in lib.skipped:
            assert bad[k.id] in k.reason, k
        assert [r.id for r in lib.records("panda", "valve")] == good and len(lib.skipped) == len(bad)
        paths = lib.export_npz(tmp_path / "npz")
        assert len(paths) == len(good) and len(lib.skipped) == len(bad)
        with pytest.raises(CorruptRecordError, match=f"record {sorted(bad)[0]} is corrupt"):
            lib.get(sorted(bad)[0])
        with pytest.raises(LibraryError, match="corrupt"):
            lib.integrity_check()


def test_cli_list_and_export_report_skipped_records(tmp_path, rng):
    from typer.testing import CliRunner

    from ugm.cli import app

    db = tmp_path / "lib.db"
    good, bad = _corrupt(db, rng)
    r = CliRunner().invoke(app, ["library", "list", "--db", str(db)], catch_exceptions=False)
    out = " ".join(r.output.split())
    assert r.exit_code == 0 and f"{len(good)} executions" in out and f"skipped {len(bad)} corrupt records" in out
    r = CliRunner().invoke(app, ["library", "export", "--db", str(db), "--out", str(tmp_path / "o")])
    out = " ".join(r.output.split())
    assert r.exit_code == 0 and f"wrote {len(good)} NPZ files" in out and f"skipped {len(bad)}" in out


def test_a_library_missing_its_table_gives_a_clear_error(tmp_path, rng):
    import subprocess
    import sys

    db = tmp_path / "lib.db"
    with Library(db) as lib:
        lib.add(traj(rng), robot="panda", task="valve")
        lib._conn.execute("DROP TABLE executions")  # under an open library: reads give a LibraryError
        with pytest.raises(LibraryError, match="without its 'executions' table"):
            lib.list()
    with pytest.raises(LibraryError, match="without its 'executions' table"):
        Library(db)
    r = subprocess.run(
        [sys.executable, "-m", "ugm", "library", "list", "--db", str(db)], capture_output=True, text=True
    )
    err = " ".join(r.stderr.split())  # rich wraps the one line at the terminal width
    assert r.returncode == 2 and "Traceback" not in err and err.count("error:") == 1 and "'executions' table" in err


@pytest.mark.parametrize(
    "content",
    [b"", b"hello, not a database\n" * 10, "sqlite-no-tables", "sqlite-foreign"],
    ids=["zero-byte", "text", "sqlite-empty", "sqlite-foreign"],
)
def test_an_existing_file_that_is_not_a_library_is_refused_and_left_untouched(tmp_path, content):
    from typer.testing import CliRunner

    from ugm.cli import app

    f = tmp_path / "x.db"
    if isinstance(content, bytes):
        f.write_bytes(content)
    else:
        c = sqlite3.connect(f)
        if content == "sqlite-foreign":
            c.execute("CREATE TABLE t (x)")
        c.execute("PRAGMA user_version=1")  # not empty, no application id
        c.commit()
        c.close()
    before = f.read_bytes()
    with pytest.raises(LibraryError, match="not a|empty"):
        Library(f)
    for cmd in ("list", "import"):  # `import` may create a library, but never over an existing file
        r = CliRunner().invoke(
            app, ["library", cmd, *([str(tmp_path / "none.npz")] if cmd == "import" else []), "--db", str(f)]
        )
        assert isinstance(r.exception, LibraryError) and str(f) in str(r.exception)  # the entry point: exit 2
    assert f.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if p.name != "x.db"]  # no -wal/-shm, no temporary file left


def test_only_a_path_that_does_not_exist_becomes_a_library(tmp_path, rng):
    db = tmp_path / "new.db"
    with Library(db) as lib:
        assert lib._conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        # acknowledged means on disk: synchronous=FULL (2)
        assert lib._conn.execute("PRAGMA synchronous").fetchone()[0] == 2
        lib.add(traj(rng), robot="panda", task="valve")
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("new.db")) == []
    with Library(db) as lib:
        assert lib.count() == 1


def test_the_same_execution_is_stored_once(tmp_path, rng):
    from monitoring.errors import DuplicateRecordError

    tr = traj(rng)
    with Library(tmp_path / "lib.db") as lib:
        i = lib.add(tr, robot="panda", task="valve")
        with pytest.raises(DuplicateRecordError, match=f"already stored as record {i}") as e:
            lib.add(Trajectory(tr.t, tr.q.copy(), NAMES, "success", {"other": "meta"}), robot="panda", task="valve")
        assert e.value.existing_id == i
        lib.add(tr, robot="panda", task="valve", label="failure")  # another label is another execution
        assert lib.count() == 2


def test_import_is_idempotent_after_a_crash(tmp_path, rng):
    from typer.testing import CliRunner

    from ugm.cli import app

    with Library(tmp_path / "a.db") as a:
        for k in range(3):
            a.add(traj(rng), robot="panda", task="valve", grow_index=k, seed=k)
        for _ in range(3):  # recorded through the service: no grow index
            a.add(traj(rng, label="failure"), robot="panda", task="valve", meta={"source": "service"})
        paths = a.export_npz(tmp_path / "npz")
    with Library(tmp_path / "b.db") as b:
        first = b.import_npz(paths[1:4])  # the part an interrupted import stored
    r = CliRunner().invoke(app, ["library", "import", *map(str, paths), "--db", str(tmp_path / "b.db")])
    out = " ".join(r.output.split())
    assert r.exit_code == 0 and "added 3 executions" in out and "3 already stored" in out, r.output
    with Library(tmp_path / "b.db") as b:
        again = b.import_npz(paths)
        assert b.count() == 6 and len(again.added) == 0 and len(again.already_stored) == 6
        assert again.ids[1:4] == first.ids
        assert sorted(again.ids) == sorted(s.id for s in b.list())


V1 = Path(__file__).parent / "data" / "library_v1.db"


def test_a_version_1_library_is_migrated_in_place(tmp_path):
    from monitoring.library import content_hash

    db = tmp_path / "v1.db"
    shutil.copy(V1, db)
    c = sqlite3.connect(db)
    assert c.execute("PRAGMA user_version").fetchone()[0] == 1
    before = c.execute(
        "SELECT id, robot, task, label, t, q, ee, meta, grow_index FROM executions ORDER BY id"
    ).fetchall()
    c.close()
    with Library(db) as lib:
        recs = lib.records()
        assert [r.id for r in recs] == [row[0] for row in before] == [1, 2, 3, 4, 5]
        assert [r.grow_index for r in recs] == [0, 1, 2, None, None]
        assert lib.get_plan("plan-key") == {"robot": "panda", "segments": []}
        hashes = dict(lib._conn.execute("SELECT id, content_hash FROM executions").fetchall())
        for r in recs[:4]:
            assert hashes[r.id] == content_hash(r.robot, r.task, r.label, r.channel_names, r.t, r.q)
        assert hashes[5] is None  # a duplicate version 1 stored keeps no hash: both stay
        paths = lib.export_npz(tmp_path / "npz")
        assert len(lib.import_npz(paths).already_stored) == 5  # nothing stored twice again
        assert lib.count() == 5
    c = sqlite3.connect(db)
    assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    after = c.execute(
        "SELECT id, robot, task, label, t, q, ee, meta, grow_index FROM executions ORDER BY id"
    ).fetchall()
    assert after == before
    c.close()


def test_a_failed_migration_leaves_the_version_1_file_as_it_was(tmp_path, monkeypatch):
    import monitoring.library as library

    db = tmp_path / "v1.db"
    shutil.copy(V1, db)
    calls, original = [], library.content_hash

    def failing(*a, **k):  # the third record's hash fails: two rows were already updated in the transaction
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("simulated failure in the middle of the migration")
        return original(*a, **k)

    monkeypatch.setattr(library, "content_hash", failing)
    with pytest.raises(RuntimeError, match="simulated"):
        Library(db)
    c = sqlite3.connect(db)
    assert c.execute("PRAGMA user_version").fetchone()[0] == 1
    assert "content_hash" not in {r[1] for r in c.execute("PRAGMA table_info(executions)")}
    c.close()
    monkeypatch.undo()
    with Library(db) as lib:
        assert lib.count() == 5


def test_a_library_whose_text_does_not_decode_is_a_typed_error(tmp_path):
    """Cases 83, 137 and 149 of `ugm bench readers`' library target (seed 0, a lying binary length word): the
    damaged file opens as SQLite but its text does not decode, which once escaped as a UnicodeDecodeError. Each
    case is rebuilt alone (datasets.fuzz.mutate) and must give a LibraryError; a valid file still reads."""
    from datasets.fuzz import mutate
    from ugm.cli.data_info import library_fuzz_targets, read_library_file

    target = library_fuzz_targets(tmp_path)[0]
    for index in (83, 137, 149):
        kind, blob, _ = mutate(target, 0, index)
        p = tmp_path / f"case{index}" / "lib.sqlite"
        p.parent.mkdir()
        p.write_bytes(blob)
        with pytest.raises(LibraryError, match="UnicodeDecodeError|not a usable library|integrity"):
            read_library_file(p)
    ok = tmp_path / "valid" / "lib.sqlite"
    ok.parent.mkdir()
    ok.write_bytes(target.blob)
    assert read_library_file(ok) == 3


V2 = Path(__file__).parent / "data" / "library_v2.db"
_V2_COLS = "id, robot, task, label, t, q, ee, meta, grow_index, seed, misalignment_deg, misalignment_cm, content_hash"


def test_a_version_2_library_is_migrated_in_place_as_joint_executions(tmp_path, rng):
    from datasets import Trajectory
    from monitoring.monitor import Monitor, MonitorSettings

    db = tmp_path / "v2.db"
    shutil.copy(V2, db)  # written by the schema-2 code (data/make_library_v2.py); opening migrates the copy
    c = sqlite3.connect(db)
    assert c.execute("PRAGMA user_version").fetchone()[0] == 2
    before = c.execute(f"SELECT {_V2_COLS}, slip_time_s FROM executions ORDER BY id").fetchall()
    c.close()
    with Library(db) as lib:
        recs = lib.records()
        assert [r.id for r in recs] == [1, 2, 3, 4]
        assert {r.representation for r in recs} == {"joint"}
        assert [r.event_time_s for r in recs] == [row[-1] for row in before] == [None, 0.3, None, 0.3]
        assert all(r.outcome is None and r.placement is None and r.raw is None for r in recs)
        assert lib.representations("panda", "valve") == {"joint": 4}
        assert lib.get_plan("plan-key") == {"robot": "panda", "segments": []}
        # today's joint-space libraries still load, as representation joint
        mon = Monitor.from_library(
            lib, "panda", "valve", representation="joint", settings=MonitorSettings(decimate=1, window=3)
        )
        assert len(mon) == 4 and mon.representation == "joint"
        # the id sequence is kept: id 5 (deleted under version 2) is not reused
        names = recs[0].channel_names
        new = lib.add(Trajectory(recs[0].t, recs[0].q + 0.01, names, "success", {}), robot="panda", task="valve")
        assert new == 6
        # the grow-index key includes the representation: a task row may reuse grow index 0
        q_task = rng.normal(size=(len(recs[0].t), 3))
        lib.add(
            Trajectory(recs[0].t, q_task, ("a", "b", "c"), "success", {}),
            robot="panda",
            task="valve",
            grow_index=0,
            representation="task",
        )
        with pytest.raises(LibraryError, match="already stored"):
            lib.add(
                Trajectory(recs[0].t, q_task + 1, ("a", "b", "c"), "failure", {}),
                robot="panda",
                task="valve",
                grow_index=0,
                representation="task",
            )
        lib.put_fit("panda", "valve", "joint", "d1", {"chosen": 1})
        assert lib.get_fit("panda", "valve", "joint", "d1") == {"chosen": 1}
    c = sqlite3.connect(db)
    assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 3
    after = c.execute(f"SELECT {_V2_COLS}, event_time_s FROM executions WHERE id <= 4 ORDER BY id").fetchall()
    assert after == before
    c.close()


def test_a_failed_version_2_migration_leaves_the_file_as_it_was(tmp_path, monkeypatch):
    import monitoring.library as library

    db = tmp_path / "v2.db"
    shutil.copy(V2, db)
    original = V2.read_bytes()
    # the rows are copied and the old table dropped before this statement fails: the transaction rolls it back
    monkeypatch.setattr(library, "_V3_TABLES", library._V3_TABLES + ";\nCREATE TABLE executions (x)")
    with pytest.raises(LibraryError):
        Library(db)
    c = sqlite3.connect(db)
    assert c.execute("PRAGMA user_version").fetchone()[0] == 2
    cols = {r[1] for r in c.execute("PRAGMA table_info(executions)")}
    assert "slip_time_s" in cols and "representation" not in cols
    tables = {r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert "executions_v3" not in tables and "fits" not in tables
    assert c.execute("SELECT COUNT(*) FROM executions").fetchone()[0] == 4
    c.close()
    assert len(original) > 0
    monkeypatch.undo()
    with Library(db) as lib:
        assert lib.count() == 4
