"""The acceptance commands of the character issue, run as a user would (subprocess)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import trimesh

from egoavatar.character.docs import skeleton_markdown

EGOAVATAR = [sys.executable, "-m", "egoavatar.cli.main"]
ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run([*EGOAVATAR, *args], capture_output=True, text=True, check=check, cwd=ROOT)


def test_info_json_meets_the_acceptance_ranges():
    facts = json.loads(run("character", "info", "--subject", "s1", "--json").stdout)
    assert 4500 <= facts["vertices"] <= 5300
    assert 8900 <= facts["faces"] <= 10600
    assert facts["dof"] == 54 and facts["keypoints"] == 25
    assert 440 <= facts["graph_nodes"] <= 540
    assert facts["max_skin_weight_row_error"] < 1e-5
    assert facts["uv_coverage_256"] >= 0.35
    assert facts["surface_error_cm"] < 0.5
    assert facts["anny_version"] and facts["phenotype"]["gender"] == 1.0


def test_export_glb_opens_with_the_reported_face_count(tmp_path):
    out = tmp_path / "s1_tpose.glb"
    run("character", "export", "--subject", "s1", "--pose", "tpose", "--out", str(out))
    mesh = trimesh.load(out, force="mesh")
    faces = json.loads(run("character", "info", "--subject", "s1", "--json").stdout)["faces"]
    assert len(mesh.faces) == faces
    # the T-pose really spreads the arms wider than the A-pose rest
    rest = tmp_path / "rest.glb"
    run("character", "export", "--subject", "s1", "--pose", "rest", "--out", str(rest))
    assert mesh.extents[0] > trimesh.load(rest, force="mesh").extents[0] + 0.2


def test_errors_are_one_clear_line():
    r = run("character", "info", "--subject", "s7", check=False)
    assert r.returncode == 2 and "unknown subject 's7'" in r.stderr and "Traceback" not in r.stderr
    r = run("character", "export", "--pose", "moonwalk", "--out", "/tmp/x.glb", check=False)
    assert r.returncode == 2 and "unknown pose" in r.stderr
    r = run("character", "export", "--out", "/tmp/x.fbx", check=False)
    assert r.returncode == 2 and "unsupported export format" in r.stderr


def test_every_command_has_help():
    for args in (["--help"], ["character", "--help"], ["character", "build", "--help"],
                 ["character", "info", "--help"], ["character", "export", "--help"],
                 ["character", "dof-table", "--help"]):
        assert "Usage" in run(*args).stdout


def test_skeleton_doc_is_current():
    assert (ROOT / "docs" / "SKELETON.md").read_text() == skeleton_markdown()
