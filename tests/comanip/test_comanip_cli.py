"""``ugm comanip`` end to end and its bad inputs: each is one line on stderr and exit code 2, with nothing
written."""

from __future__ import annotations

import json
import sys

import pytest
import yaml

from ugm.cli import main
from ugm.config import ComanipConfig
from ugm.tasks.comanip import board_object


def _run(monkeypatch, capsys, args):
    monkeypatch.setattr(sys, "argv", ["ugm", *args])
    with pytest.raises(SystemExit) as e:
        main()
    io = capsys.readouterr()
    return e.value.code, io.out, " ".join(io.err.split())  # rich wraps long lines


@pytest.fixture
def quick_config(tmp_path):
    """The defaults with a shorter hold before and after the motion, and a fixed 4 ms perception charge."""
    p = tmp_path / "quick.yaml"
    p.write_text(yaml.safe_dump({"comanip": {"warmup_s": 0.8, "settle_s": 0.5, "compute_s": 0.004}}))
    return p


def test_bad_flags_exit_2(monkeypatch, capsys, tmp_path):
    code, _, err = _run(monkeypatch, capsys, ["comanip", "--motion", "4", "--out", str(tmp_path / "o")])
    assert code == 2 and "--motion" in err
    code, _, err = _run(monkeypatch, capsys, ["comanip", "--motion", "2", "--variant", "nope", "--out", str(tmp_path)])
    assert code == 2 and "--variant must be plain, bias or occluded" in err
    code, _, err = _run(monkeypatch, capsys, ["comanip", "--motion", "2", "--vcp", "0,0", "--out", str(tmp_path)])
    assert code == 2 and "--vcp must be 3 comma-separated numbers" in err
    code, _, err = _run(monkeypatch, capsys, ["bench", "comanip", "--motions", "1,5", "--out", str(tmp_path)])
    assert code == 2 and "--motions" in err


def test_an_object_file_that_disagrees_with_the_board_is_refused(monkeypatch, capsys, tmp_path):
    obj = board_object(ComanipConfig())
    markers = []
    for m in obj.markers:
        t = [float(v) for v in m.T_obj_marker.translation]
        if m.id == 1:
            t[0] += 0.0015
        markers.append(
            {"id": m.id, "size_m": m.size_m, "T_obj_marker": {"translation_m": t, "quaternion_xyzw": [0, 0, 0, 1]}}
        )
    f = tmp_path / "ladder.yml"
    f.write_text(yaml.safe_dump({"name": "ladder", "dictionary": obj.dictionary, "markers": markers}))
    out = tmp_path / "out"
    code, _, err = _run(monkeypatch, capsys, ["comanip", "--motion", "1", "--object", str(f), "--out", str(out)])
    assert code == 2
    assert "ComanipRefused: object 'ladder': marker 1 is 1.5 mm from where the board has it" in err
    assert err.startswith("error: ComanipRefused:") and err.count("error:") == 1 and not out.exists()


@pytest.mark.slow
def test_a_control_point_off_the_board_is_refused_with_the_arm_still(monkeypatch, capsys, tmp_path, quick_config):
    out = tmp_path / "out"
    args = ["--config", str(quick_config), "comanip", "--motion", "2", "--vcp", "0,0,0.2", "--out", str(out)]
    code, _, err = _run(monkeypatch, capsys, args)
    assert code == 2 and "20.0 cm off the board" in err and not out.exists()


@pytest.mark.slow
def test_comanip_writes_its_json_and_figure(monkeypatch, capsys, tmp_path, quick_config):
    out = tmp_path / "out"
    args = ["--config", str(quick_config), "comanip", "--motion", "3", "--variant", "bias", "--seed", "1"]
    code, stdout, _ = _run(monkeypatch, capsys, [*args, "--out", str(out)])
    assert code == 0
    d = json.loads((out / "comanip.json").read_text())
    assert d["motion"] == 3 and d["variant"] == "bias" and d["seed"] == 1 and d["pivot"] == "partner"
    assert d["achieved_deg"] == pytest.approx(20.0, abs=0.2) and d["stops"] == []
    s = d["series_30hz"]
    assert len(s["t"]) == len(s["obj_true"]) == len(s["obj_cmd"]) > 100
    assert s["obj_cmd"][0][0] is None  # not commanded before the motion starts
    assert (out / "comanip.png").stat().st_size > 20000
    assert yaml.safe_load((out / "config.yaml").read_text())["comanip"]["settle_s"] == 0.5
    assert "commanded / achieved / tracked" in stdout
