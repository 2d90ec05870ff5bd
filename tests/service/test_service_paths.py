"""Files through the API: ``template`` (align, plan) and ``robot`` (plan) are library names or files under the
configured roots, resolved and checked before anything is opened; an unknown name and a file outside the roots
get the same reply; no reply quotes a file.

The server runs in this process (uvicorn in a thread, heavy work on threads) so an audit hook sees every
``open`` it makes while the probes run.
"""

from __future__ import annotations

import io
import json

import httpx
import numpy as np
import pytest
from service_harness import API_KEY, OpenWatch, inprocess_server

from ugm.config import ConfigError

SECRET = "password: hunter2-ugm-test"
HINT = {"parent": "cam", "child": "obj", "translation_m": [0.0, 0.0, 0.8], "quaternion_xyzw": [0, 0, 0, 1]}
T_BASE_OBJ = {"parent": "base", "child": "obj", "translation_m": [0.5, 0.0, 0.4], "quaternion_xyzw": [0, 0, 0, 1]}


def _outside(tmp) -> dict:
    """Files the server must never open (each holds the secret line) and symlinks to them from elsewhere."""
    out = tmp / "outside"
    out.mkdir()
    files = {
        "yaml": out / "notes.yaml",
        "pcd": out / "scan.pcd",
        "urdf": out / "arm.urdf",
        "stl": out / "part.stl",
    }
    files["yaml"].write_text(f"{SECRET}\nkind: [unclosed\n")
    files["pcd"].write_text(f"# {SECRET}\nVERSION 0.7\nFIELDS x y z\nPOINTS 1\nDATA ascii\n1 2\n")
    files["urdf"].write_text(f'<robot name="{SECRET}"><link name="a"/></robot>\n')
    files["stl"].write_text(f"solid {SECRET}\nendsolid\n")
    return files


def _cloud_npy(rng) -> bytes:
    b = io.BytesIO()
    np.save(b, rng.uniform(-0.2, 0.2, size=(2000, 3)) + [0, 0, 0.8])
    return b.getvalue()


def _probes(files: dict, links: dict) -> list[str]:
    """Absolute, .., symlink and file:// values aimed at the outside files, and at /etc/passwd."""
    vals = [str(p) for p in files.values()] + ["/etc/passwd"]
    vals += [f"../outside/{p.name}" for p in files.values()] + ["../" * 12 + "etc/passwd"]
    vals += [str(p) for p in links.values()] + [p.name for p in links.values()]
    vals += [p.as_uri() for p in files.values()] + ["file:///etc/passwd"]
    vals += ["no_such_template", "nosuch.yaml"]
    return vals


def _requests(field: str, value: str, cloud_id: str) -> tuple[str, dict]:
    if field == "align.template":
        return "/v1/align", {"cloud_id": cloud_id, "template": value, "hint": HINT}
    if field == "plan.template":
        return "/v1/plan", {"robot": "panda", "template": value, "T_base_obj": T_BASE_OBJ, "budget_s": 1.0}
    return "/v1/plan", {"robot": value, "template": "valve", "T_base_obj": T_BASE_OBJ, "budget_s": 1.0}


def _run_probes(url: str, values: list[str], rng) -> tuple[list[dict], list[str]]:
    watch = OpenWatch.get()
    with httpx.Client(base_url=url, headers={"X-API-Key": API_KEY}, timeout=120) as c:
        cloud_id = c.post("/v1/clouds?format=npy", content=_cloud_npy(rng)).json()["cloud_id"]
        rows = []
        with watch.watch() as opened:
            for field in ("align.template", "plan.template", "plan.robot"):
                for v in values:
                    path, body = _requests(field, v, cloud_id)
                    r = c.post(path, json=body)
                    rows.append({"field": field, "value": v, "status": r.status_code, "text": r.text})
        return rows, list(opened)


def test_no_file_outside_the_roots_is_opened_and_every_refusal_is_the_same(tmp_path, rng):
    """No roots configured (the default): only library names work; nothing else is opened, whatever the value."""
    files = _outside(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    links = {k: elsewhere / f"link_{p.name}" for k, p in files.items()}
    for k, link in links.items():
        link.symlink_to(files[k])
    values = _probes(files, links)
    with inprocess_server(tmp_path / "srv") as srv:
        rows, opened = _run_probes(srv.url, values, rng)
    secret_files = {str(p.resolve()) for p in files.values()} | {"/etc/passwd"}
    assert not secret_files & set(opened), sorted(secret_files & set(opened))
    for row in rows:
        assert "hunter2" not in row["text"] and "root:" not in row["text"], row
    for field in ("align.template", "plan.template", "plan.robot"):
        replies = {(r["status"], r["text"]) for r in rows if r["field"] == field}
        assert len(replies) == 1, (field, replies)  # unknown name and existing file: one reply
        status, text = replies.pop()
        body = json.loads(text)
        assert status == 404 and body["error"] in ("unknown_template", "unknown_robot"), body
        assert body["detail"].startswith(field.split(".")[1] + ": ")


@pytest.fixture(scope="module")
def rooted(tmp_path_factory):
    """A server with a template root and a robot root holding good files, bad files, symlinks out and files that
    name files outside."""
    tmp = tmp_path_factory.mktemp("rooted")
    files = _outside(tmp)
    troot, rroot = tmp / "roots" / "templates", tmp / "roots" / "robots"
    troot.mkdir(parents=True)
    rroot.mkdir(parents=True)
    (troot / "disk.yaml").write_text("name: my_disk\nkind: disk\nparams: {radius: 0.1, thickness: 0.02}\n")
    (troot / "broken.yaml").write_text(f"{SECRET}\nkind: [unclosed\n")
    (troot / "broken.pcd").write_text(f"# {SECRET}\nVERSION 0.7\nFIELDS x y z\nPOINTS 9\nDATA ascii\n1 2\n")
    (troot / "names_outside.yaml").write_text(f"name: m\nkind: mesh\nfile: {files['stl']}\n")
    (troot / "names_up.yaml").write_text("name: m\nkind: mesh\nfile: ../../outside/part.stl\n")
    (troot / "textured.ply").write_text(
        "ply\nformat ascii 1.0\ncomment TextureFile ../../outside/notes.yaml\nelement vertex 3\n"
        "property float x\nproperty float y\nproperty float z\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    )
    (troot / "link.yaml").symlink_to(files["yaml"])
    (rroot / "link.urdf").symlink_to(files["urdf"])
    (rroot / "broken.urdf").write_text(f"<robot><{SECRET}\n")
    (rroot / "mesh_outside.urdf").write_text(
        '<robot name="r"><link name="a"><collision><geometry><mesh filename="../../outside/part.stl"/>'
        "</geometry></collision></link></robot>\n"
    )
    with inprocess_server(tmp / "srv", template_roots=[str(troot)], robot_roots=[str(rroot)]) as srv:
        yield srv, files, troot, rroot


def test_a_template_under_the_roots_is_used(rooted, rng):
    srv, files, troot, _ = rooted
    with httpx.Client(base_url=srv.url, headers={"X-API-Key": API_KEY}, timeout=120) as c:
        cloud_id = c.post("/v1/clouds?format=npy", content=_cloud_npy(rng)).json()["cloud_id"]
        for value in ("disk.yaml", str(troot / "disk.yaml")):  # relative to a root, or absolute
            r = c.post("/v1/align", json={"cloud_id": cloud_id, "template": value, "hint": HINT})
            assert r.status_code == 200, r.text
            assert r.json()["template"] == "my_disk"


def test_files_under_the_roots_cannot_reach_outside_or_quote_themselves(rooted, rng):
    srv, files, troot, rroot = rooted
    with httpx.Client(base_url=srv.url, headers={"X-API-Key": API_KEY}, timeout=120) as c:
        cloud_id = c.post("/v1/clouds?format=npy", content=_cloud_npy(rng)).json()["cloud_id"]
        unknown = c.post("/v1/align", json={"cloud_id": cloud_id, "template": "nope", "hint": HINT})
        assert unknown.status_code == 404
        with OpenWatch.get().watch() as opened:
            answers = {}
            for v in ("broken.yaml", "broken.pcd", "names_outside.yaml", "names_up.yaml", "textured.ply", "link.yaml"):
                answers[v] = c.post("/v1/align", json={"cloud_id": cloud_id, "template": v, "hint": HINT})
            for v in ("link.urdf", "broken.urdf", "mesh_outside.urdf"):
                body = {"robot": v, "template": "valve", "T_base_obj": T_BASE_OBJ, "budget_s": 1.0}
                answers["robot:" + v] = c.post("/v1/plan", json=body)
            opened = list(opened)
    outside = {str(p.resolve()) for p in files.values()}
    assert not outside & set(opened), sorted(outside & set(opened))
    for v, r in answers.items():
        assert "hunter2" not in r.text, (v, r.text)
    # a symlink out of a root is a file outside it: the same reply as an unknown name
    assert (answers["link.yaml"].status_code, answers["link.yaml"].text) == (unknown.status_code, unknown.text)
    for v in ("broken.yaml", "broken.pcd", "names_outside.yaml", "names_up.yaml", "textured.ply"):
        assert answers[v].status_code == 400, (v, answers[v].text)
        assert answers[v].json() == {"error": "invalid_template", "detail": "template: not a valid template file"}
    assert (
        answers["robot:link.urdf"].status_code == 404 and answers["robot:link.urdf"].json()["error"] == "unknown_robot"
    )
    for v in ("broken.urdf", "mesh_outside.urdf"):
        assert answers["robot:" + v].json() == {"error": "invalid_robot", "detail": "robot: not a valid robot file"}


def test_a_root_that_is_not_a_folder_fails_at_start(tmp_path):
    from ugm.config import load_config
    from ugm.service.app import create_app

    cfg = load_config(
        env={"UGM_API_KEY": API_KEY},
        overrides={
            "service": {"template_roots": [str(tmp_path / "missing")], "audit_log": str(tmp_path / "a.jsonl")},
            "monitoring": {"db_path": str(tmp_path / "l.db")},
        },
    )
    with pytest.raises(ConfigError, match=r"service.template_roots entry 1 .*folder not found"):
        create_app(cfg)
