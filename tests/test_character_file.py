"""Character files and avatar bundles: round trip, and clear errors for every kind of damage."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from egoavatar.bundle import AvatarBundle, append_to_component, register_component
from egoavatar.character.model import Character
from egoavatar.errors import BundleError, CharacterFileError, NotFoundError
from egoavatar.paths import avatars_dir


@pytest.fixture()
def char_file():
    return avatars_dir() / "s1" / "character.safetensors"


def test_round_trip(s1, tmp_path):
    s1.save(tmp_path / "c.safetensors")
    c = Character.load(tmp_path / "c.safetensors")
    torch.testing.assert_close(c.template.vertices, s1.template.vertices)
    assert torch.equal(c.vertex_nodes, s1.vertex_nodes)
    assert c.meta == s1.meta and set(c.poses) == set(s1.poses)


def test_truncated_file_raises_clear_error(char_file, tmp_path):
    bad = tmp_path / "trunc.safetensors"
    bad.write_bytes(char_file.read_bytes()[: char_file.stat().st_size // 2])
    with pytest.raises(CharacterFileError, match="truncated or corrupt"):
        Character.load(bad)


def test_garbage_file_raises_clear_error(tmp_path):
    bad = tmp_path / "garbage.safetensors"
    bad.write_bytes(b"\x00\x01not a character at all" * 100)
    with pytest.raises(CharacterFileError, match="not a readable safetensors"):
        Character.load(bad)


def _rewrite(src, dst, metadata_patch=None, drop=None):
    from safetensors import safe_open

    with safe_open(str(src), framework="pt") as fh:
        meta = dict(fh.metadata())
    tensors = load_file(str(src))
    if drop:
        tensors.pop(drop)
    meta.update(metadata_patch or {})
    save_file(tensors, str(dst), metadata=meta)


def test_newer_schema_is_refused(char_file, tmp_path):
    dst = tmp_path / "newer.safetensors"
    _rewrite(char_file, dst, {"schema_version": "99"})
    with pytest.raises(CharacterFileError, match="schema version 99, newer"):
        Character.load(dst)


def test_wrong_format_is_refused(char_file, tmp_path):
    dst = tmp_path / "other.safetensors"
    _rewrite(char_file, dst, {"format": "someone.else"})
    with pytest.raises(CharacterFileError, match="not an egoavatar character file"):
        Character.load(dst)


def test_missing_tensor_is_named(char_file, tmp_path):
    dst = tmp_path / "missing.safetensors"
    _rewrite(char_file, dst, drop="graph_edges")
    with pytest.raises(CharacterFileError, match="graph_edges"):
        Character.load(dst)


def test_missing_file(tmp_path):
    with pytest.raises(CharacterFileError, match="does not exist"):
        Character.load(tmp_path / "nope.safetensors")


def test_bundle_hash_mismatch_is_detected(tmp_path):
    dst = tmp_path / "s1"
    shutil.copytree(avatars_dir() / "s1", dst)
    AvatarBundle.open(dst)  # intact copy verifies
    data = bytearray((dst / "character.safetensors").read_bytes())
    data[-10] ^= 0xFF
    (dst / "character.safetensors").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256"):
        AvatarBundle.open(dst)


def test_bundle_missing_component_and_bad_manifest(tmp_path):
    dst = tmp_path / "s1"
    shutil.copytree(avatars_dir() / "s1", dst)
    (dst / "character.safetensors").unlink()
    with pytest.raises(BundleError, match="missing"):
        AvatarBundle.open(dst)
    (dst / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        AvatarBundle.open(dst)


def test_register_component_records_hash_and_command(tmp_path):
    (tmp_path / "x.bin").write_bytes(b"abc")
    m = register_component(tmp_path, "x", "x.bin", "make x", "s9")
    assert m["components"]["x"]["sha256"].startswith("ba7816bf")
    assert json.loads((tmp_path / "manifest.json").read_text())["components"]["x"]["command"] == "make x"


def test_rejected_runs_survive_the_component_being_registered_again(tmp_path):
    (tmp_path / "x.bin").write_bytes(b"abc")
    assert not append_to_component(tmp_path, "x", "rejected_runs", {"run_dir": "r0"})  # not registered yet
    register_component(tmp_path, "x", "x.bin", "run 1", "s9", extra={"runs": [1]})
    assert append_to_component(tmp_path, "x", "rejected_runs", {"run_dir": "r2"})
    (tmp_path / "x.bin").write_bytes(b"abcd")
    entry = register_component(tmp_path, "x", "x.bin", "run 3", "s9", extra={"runs": [1, 3]})["components"]["x"]
    assert entry["rejected_runs"] == [{"run_dir": "r2"}] and entry["runs"] == [1, 3] and entry["command"] == "run 3"
    assert entry["bytes"] == 4


def test_unknown_avatar():
    with pytest.raises(NotFoundError, match="unknown avatar 'nobody'"):
        AvatarBundle.open("nobody")


def test_unknown_pose(s1):
    with pytest.raises(NotFoundError, match="unknown pose"):
        s1.named_pose("backflip")
