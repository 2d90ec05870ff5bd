"""The one atomic writer: a failure half-way never leaves half a file and never loses the file that was there."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geometry.fileio import atomic_path, atomic_write, atomic_write_bytes, write_json, write_jsonl


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "sub" / "out.bin"
    atomic_write_bytes(p, b"old")
    with pytest.raises(RuntimeError):
        with atomic_write(p) as f:
            f.write(b"half of the new")
            raise RuntimeError("the writer died")
    assert p.read_bytes() == b"old"
    assert [x.name for x in p.parent.iterdir()] == ["out.bin"]


def test_write_json_takes_numpy_and_ends_with_a_newline(tmp_path):
    p = write_json(tmp_path / "a.json", {"a": np.arange(3), "b": np.float32(0.5), "c": np.bool_(True)})
    text = p.read_text()
    assert text.endswith("\n") and json.loads(text) == {"a": [0, 1, 2], "b": 0.5, "c": True}
    with pytest.raises(TypeError, match="not JSON serialisable"):
        write_json(tmp_path / "b.json", {"x": object()})
    assert not (tmp_path / "b.json").exists()


def test_write_jsonl_writes_one_numpy_aware_document_per_line(tmp_path):
    rows = [{"i": np.int64(k), "x": np.float64(k / 2), "ok": np.bool_(k % 2)} for k in range(3)]
    p = write_jsonl(tmp_path / "a.jsonl", rows)
    lines = p.read_text().splitlines()
    assert [json.loads(line) for line in lines] == [{"i": k, "x": k / 2, "ok": bool(k % 2)} for k in range(3)]
    with pytest.raises(TypeError, match="not JSON serialisable"):
        write_jsonl(tmp_path / "b.jsonl", [{"x": object()}])
    assert not (tmp_path / "b.jsonl").exists()  # nothing half-written


def test_atomic_path_replaces_a_folder_only_once_the_new_one_is_complete(tmp_path):
    out = tmp_path / "bag"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(out) as tmp:
            tmp.mkdir()
            (tmp / "new.txt").write_text("half")
            raise RuntimeError("the bag writer died")
    assert [x.name for x in out.iterdir()] == ["old.txt"]
    with atomic_path(out) as tmp:
        assert tmp.name == "bag" and tmp.parent != tmp_path  # the final name, in a private folder
        tmp.mkdir()
        (tmp / "new.txt").write_text("new")
    assert [x.name for x in out.iterdir()] == ["new.txt"]
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bag"]
    with atomic_path(tmp_path / "cam.yaml", suffix=".yml") as tmp:
        assert tmp.suffix == ".yml"
        tmp.write_text("x: 1\n")
    assert (tmp_path / "cam.yaml").read_text() == "x: 1\n"
