import json

import numpy as np
import pytest

from geometry import (
    PoseFileError,
    Symmetry,
    Transform,
    pose_error,
    read_pose_file,
    symmetric_pose_error,
    symmetry_group,
    write_pose_file,
)


def test_pose_error_known_answer():
    gt = Transform.from_euler("xyz", [10, 20, 30], [0.1, 0.2, 0.3], degrees=True)
    est = gt @ Transform.from_rotvec([0, 0, np.radians(7.0)], [0.0, 0.0, 0.0])
    est = Transform(est.rotation, est.translation + [0.03, 0.0, 0.04])  # 5 cm
    e = pose_error(est, gt)
    assert e.et_cm == pytest.approx(5.0, abs=1e-9)
    assert e.eq_deg == pytest.approx(7.0, abs=1e-6)
    assert e.e == pytest.approx(12.0, abs=1e-6)


def test_pose_error_matches_seed_formula():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = Transform.random(rng), Transform.random(rng)
        qo, qg = a.quat_xyzw, b.quat_xyzw
        expected = np.degrees(np.arccos(np.clip(2 * np.dot(qo, qg) ** 2 - 1, -1, 1)))
        assert pose_error(a, b).eq_deg == pytest.approx(expected, abs=1e-6)
        assert pose_error(a, b).eq_deg == pytest.approx(np.degrees((a.inverse() @ b).angle), abs=1e-5)


def test_symmetry_group_sizes():
    assert len(symmetry_group([Symmetry((0, 0, 1), 3)])) == 3
    assert len(symmetry_group([Symmetry((0, 0, 1), 2), Symmetry((1, 0, 0), 2)])) == 4  # box: D2
    assert len(symmetry_group([])) == 1


def test_symmetric_error_valve_120_deg():
    gt = Transform.from_euler("zyx", [5, 10, -20], [0.2, -0.1, 1.0], degrees=True)
    est = gt @ Transform.from_rotvec([0, 0, np.radians(120.0 + 2.0)])
    assert pose_error(est, gt).eq_deg > 100
    e = symmetric_pose_error(est, gt, [Symmetry((0, 0, 1), 3)])
    assert e.eq_deg == pytest.approx(2.0, abs=1e-6)


def test_pose_file_round_trip(tmp_path):
    T = Transform.from_euler("xyz", [0.3, -0.2, 1.1], [0.5, 0.1, 0.9])
    p = write_pose_file(tmp_path / "p.json", T, "cam", "obj")
    fp = read_pose_file(p)
    assert fp.parent == "cam" and fp.child == "obj"
    assert fp.T.almost_equal(T, atol_m=1e-12, atol_rad=1e-12)
    # matrix form
    (tmp_path / "m.json").write_text(json.dumps({"parent": "cam", "child": "obj", "matrix": T.matrix.tolist()}))
    assert read_pose_file(tmp_path / "m.json").T.almost_equal(T, atol_m=1e-12, atol_rad=1e-9)


@pytest.mark.parametrize(
    "obj, words",
    [
        ({"matrix": np.diag([1.0, 1, 2, 1]).tolist()}, "not rigid"),
        ({"matrix": [[1, 0, 0]]}, "4 rows"),
        ({"translation_m": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 2]}, "unit"),
        ({"translation_m": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1.0 + 2e-2]}, "unit"),
        ({"matrix": np.diag([1.01, 1.01, 1.01, 1]).tolist()}, "scale or shear"),
        ({"matrix": [[1, 0.03, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "scale or shear"),
        ({"matrix": np.diag([1.0, 1, -1, 1]).tolist()}, "reflection"),
        ({"translation_m": [0, float("nan"), 0], "quaternion_xyzw": [0, 0, 0, 1]}, "NaN"),
        ({"translation_m": [0, 0, 0]}, "both"),
        ({"foo": 1}, "unknown keys"),
        ({}, "needs"),
    ],
)
def test_pose_file_rejects(tmp_path, obj, words):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(obj, allow_nan=True))
    with pytest.raises(PoseFileError, match=words) as ei:
        read_pose_file(p)
    assert "bad.json" in str(ei.value)


def test_pose_file_accepts_tiny_quaternion_error(tmp_path):
    p = tmp_path / "ok.json"
    p.write_text(
        json.dumps({"parent": "a", "child": "b", "translation_m": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1 + 5e-7]})
    )
    fp = read_pose_file(p)
    assert fp.T.angle < 1e-9 and fp.projected


@pytest.mark.parametrize("digits", [7, 4, 3])
def test_rounded_rotations_are_projected_and_said_so(tmp_path, digits):
    """A rotation printed with few digits is projected to the nearest rotation, within the written precision, and
    flagged; an exactly written one is not."""
    from geometry import POSE_TOL
    from geometry.so3 import rotation_error

    T = Transform.from_rotvec([0.3, -1.1, 0.7], [0.1, -0.2, 1.3])
    M = T.matrix
    M[:3, :3] = np.round(M[:3, :3], digits)
    assert 1e-9 < rotation_error(M[:3, :3]) <= POSE_TOL
    p = tmp_path / "r.yaml"
    p.write_text(json.dumps({"parent": "cam", "child": "obj", "matrix": M.tolist()}))
    fp = read_pose_file(p)
    assert fp.projected and rotation_error(fp.T.rotation) < 1e-12
    assert fp.T.almost_equal(T, atol_m=1e-12, atol_rad=2 * 10.0**-digits)
    exact = tmp_path / "e.json"
    exact.write_text(json.dumps({"parent": "cam", "child": "obj", "matrix": T.matrix.tolist()}))
    assert not read_pose_file(exact).projected  # 17 digits: rounding, not projection


def _sheared(dev: float) -> np.ndarray:
    """A rigid 4x4 pose whose rotation block carries a shear with ``max|R^T R - I|`` = ``dev``."""
    T = Transform.from_rotvec([0.3, -1.1, 0.7], [0.1, -0.2, 1.3])
    M = T.matrix
    S = np.eye(3)
    S[0, 1] = dev
    M[:3, :3] = M[:3, :3] @ S
    return M


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_one_pose_tolerance_projects_7e5_and_refuses_5e3_shear(tmp_path, suffix):
    """POSE_TOL is 1e-3 for matrices and quaternions: a rotation off by 7e-5 (a ground truth printed with seven
    digits) is projected and flagged; a shear or a quaternion norm off by 5e-3 is refused, naming the problem."""
    from geometry import POSE_TOL
    from geometry.so3 import rotation_error

    assert POSE_TOL == 1e-3
    ok = _sheared(7e-5)
    assert rotation_error(ok[:3, :3]) == pytest.approx(7e-5, rel=0.01)
    p = tmp_path / f"ok{suffix}"
    p.write_text(json.dumps({"parent": "cam", "child": "obj", "matrix": ok.tolist()}))
    fp = read_pose_file(p)
    assert fp.projected and rotation_error(fp.T.rotation) < 1e-12
    bad = tmp_path / f"shear{suffix}"
    bad.write_text(json.dumps({"parent": "cam", "child": "obj", "matrix": _sheared(5e-3).tolist()}))
    with pytest.raises(PoseFileError, match=r"'matrix' is not rigid: .* = 5\.00e-03, above the 0\.001"):
        read_pose_file(bad)
    q = Transform.from_rotvec([0.3, -1.1, 0.7]).quat_xyzw
    for off, good in ((7e-5, True), (5e-3, False)):
        qp = tmp_path / f"q{off}{suffix}"
        qp.write_text(
            json.dumps(
                {"parent": "a", "child": "b", "translation_m": [0, 0, 1], "quaternion_xyzw": list(q * (1 + off))}
            )
        )
        if good:
            r = read_pose_file(qp)
            assert r.projected and r.T.almost_equal(Transform.from_quat(q, [0, 0, 1]), atol_m=1e-12, atol_rad=1e-9)
        else:
            with pytest.raises(PoseFileError, match="'quaternion_xyzw' is not a unit quaternion"):
                read_pose_file(qp)


def test_pose_file_missing_and_garbage(tmp_path):
    with pytest.raises(PoseFileError, match="not found"):
        read_pose_file(tmp_path / "nope.json")
    (tmp_path / "g.json").write_text("{not json")
    with pytest.raises(PoseFileError, match="not valid JSON"):
        read_pose_file(tmp_path / "g.json")


# ------------------------------------------------------------------------------------------------ bounded parsing
@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_pose_file_nested_100000_deep_is_one_clear_error(tmp_path, suffix):
    p = tmp_path / f"deep{suffix}"
    p.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(PoseFileError, match=rf"deep\{suffix}: nested deeper than 32 levels"):
        read_pose_file(p)


def test_yaml_block_nesting_is_bounded_too(tmp_path):
    p = tmp_path / "block.yaml"
    p.write_text("".join(" " * i + "- \n" for i in range(600)))  # 600 levels: within the size limit
    with pytest.raises(PoseFileError, match="nested deeper than 32 levels"):
        read_pose_file(p)


def test_pose_file_size_is_checked_before_reading(tmp_path):
    from geometry.posefile import MAX_POSE_FILE_BYTES

    p = tmp_path / "big.json"
    p.write_text(
        json.dumps({"parent": "a", "child": "b", "matrix": np.eye(4).tolist(), "x": " " * MAX_POSE_FILE_BYTES})
    )
    with pytest.raises(PoseFileError, match=rf"big\.json: \d+ bytes, above the {MAX_POSE_FILE_BYTES} bytes"):
        read_pose_file(p)


@pytest.mark.parametrize(
    "text, words",
    [
        ('{"translation_m": [1' + "0" * 5000 + ', 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}', "not valid JSON"),
        ('{"translation_m": [1' + "0" * 400 + ', 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}', "beyond the float range"),
        ('"[[[["', "must be a JSON object"),
        ("\xff\xfe", "not UTF-8"),
    ],
)
def test_pose_file_odd_json_gives_pose_errors(tmp_path, text, words):
    p = tmp_path / "odd.json"
    p.write_bytes(text.encode("latin-1") if text.startswith("\xff") else text.encode())
    with pytest.raises(PoseFileError, match=words):
        read_pose_file(p)


def test_yaml_pose_file_round_trip_and_errors(tmp_path):
    T = Transform.from_euler("xyz", [0.3, -0.2, 1.1], [0.5, 0.1, 0.9])
    p = write_pose_file(tmp_path / "p.yaml", T, "cam", "obj")
    assert "translation_m" in p.read_text() and not p.read_text().lstrip().startswith("{")
    fp = read_pose_file(p)
    assert (fp.parent, fp.child) == ("cam", "obj") and fp.T.almost_equal(T, atol_m=1e-12, atol_rad=1e-12)
    (tmp_path / "bad.yml").write_text("parent: [unclosed\n")
    with pytest.raises(PoseFileError, match=r"bad\.yml: not valid YAML"):
        read_pose_file(tmp_path / "bad.yml")
    (tmp_path / "nan.yaml").write_text("translation_m: [0, .nan, 0]\nquaternion_xyzw: [0, 0, 0, 1]\n")
    with pytest.raises(PoseFileError, match="NaN"):
        read_pose_file(tmp_path / "nan.yaml")


def test_yaml_integer_beyond_the_digit_limit_is_a_pose_error(tmp_path):
    p = tmp_path / "long.yaml"
    p.write_text("translation_m: [1" + "0" * 5000 + ", 0, 0]\nquaternion_xyzw: [0, 0, 0, 1]\n")
    with pytest.raises(PoseFileError, match=r"long\.yaml: not a valid YAML value"):
        read_pose_file(p)
