"""BVH reading (every shipped source file, malformed files), forward kinematics, export, and the clip library."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from egoavatar.bvh import (
    Bvh,
    bvh_global,
    bvh_rest_positions,
    character_bvh,
    format_bvh,
    parse_bvh,
    read_bvh,
    write_bvh,
)
from egoavatar.errors import InvalidInputError, NotFoundError
from egoavatar.studio import mocap

MOCAP = Path("/work/shared/mocap")

SMALL = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Spine
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 5 0
\t\t}
\t}
\tJOINT Arm
\t{
\t\tOFFSET 10 0 0
\t\tCHANNELS 4 Yrotation Xposition Zrotation Yposition
\t}
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 0 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 30 0 0 45 2 90 3
"""


def _rot(axis: str, deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    i, j = {"X": (1, 2), "Y": (2, 0), "Z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _naive_fk(bvh: Bvh, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Oracle: one frame, elementary rotations multiplied in channel order, offsets plus position channels."""
    G, P = [], []
    for j, (start, cs) in enumerate(zip(bvh.channel_starts(), bvh.channels, strict=True)):
        R, t = np.eye(3), bvh.offsets[j].copy()
        for k, c in enumerate(cs):
            if c.endswith("rotation"):
                R = R @ _rot(c[0], row[start + k])
            else:
                t["XYZ".index(c[0])] += row[start + k]
        p = bvh.parents[j]
        G.append(R if p < 0 else G[p] @ R)
        P.append(t if p < 0 else P[p] + G[p] @ t)
    return np.stack(G), np.stack(P)


# ----------------------------------------------------------------------------------------- the real files
@pytest.mark.parametrize("folder", ["cmu_mb", "cmu_other"])
def test_every_source_bvh_imports(folder):
    d = MOCAP / folder
    if not d.is_dir():
        pytest.skip(f"{d} is not available")
    files = sorted(d.glob("*.bvh"))
    assert files
    for f in files:
        bvh = read_bvh(f, scale=0.01)
        assert bvh.num_frames > 100 and bvh.num_channels == sum(len(c) for c in bvh.channels)
        assert np.isfinite(bvh.motion).all()
        R, P = bvh_global(bvh, bvh.motion[:: max(1, bvh.num_frames // 8)])
        assert torch.isfinite(P).all()
        assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-9)
        if folder == "cmu_mb":
            assert (bvh.num_joints, bvh.num_channels, round(bvh.fps)) == (31, 96, 120)
            assert bvh.names[0] == "Hips"


def test_fk_matches_the_naive_oracle():
    bvh = parse_bvh(SMALL.replace("\n", "\r\n"), scale=0.1, source="small.bvh")
    assert bvh.names == ["Hips", "Spine", "Arm"] and bvh.parents == [-1, 0, 0]
    assert bvh.channels[2] == ("Yrotation", "Xposition", "Zrotation", "Yposition")
    np.testing.assert_allclose(bvh.offsets[1], [0, 1.0, 0])
    np.testing.assert_allclose(bvh.end_sites[1], [0, 0.5, 0])
    np.testing.assert_allclose(bvh.motion[1, [0, 1, 2, 10, 12]], [0.1, 0.2, 0.3, 0.2, 0.3])  # positions scaled
    R, P = bvh_global(bvh)
    for t in range(bvh.num_frames):
        G, Pn = _naive_fk(bvh, bvh.motion[t])
        np.testing.assert_allclose(R[t].numpy(), G, atol=1e-12)
        np.testing.assert_allclose(P[t].numpy(), Pn, atol=1e-12)
    # root Zrotation 90 turns the spine's +y offset to −x; Arm's local: Ry(45)·Rz(90), translated (1+0.2, 0.3, 0)
    np.testing.assert_allclose(P[1, 1].numpy(), [0.1 - 1.0, 0.2, 0.3], atol=1e-12)


@pytest.mark.skipif(not (MOCAP / "cmu_mb" / "02_01.bvh").is_file(), reason="shared mocap not available")
def test_fk_of_a_real_clip_matches_the_oracle():
    bvh = read_bvh(MOCAP / "cmu_mb" / "02_01.bvh", scale=mocap.CMU_UNIT)
    R, P = bvh_global(bvh, bvh.motion[[0, 50, 200]])
    for k, t in enumerate((0, 50, 200)):
        G, Pn = _naive_fk(bvh, bvh.motion[t])
        np.testing.assert_allclose(R[k].numpy(), G, atol=1e-10)
        np.testing.assert_allclose(P[k].numpy(), Pn, atol=1e-10)
    # CMU conventions: left is +x, toes point +z, y up, standing hip height about 0.96 m
    rest, ends = bvh_rest_positions(bvh)
    assert rest[bvh.joint("LeftUpLeg"), 0] > 0 > rest[bvh.joint("RightUpLeg"), 0]
    assert ends[bvh.joint("LeftToeBase")][2] > rest[bvh.joint("LeftFoot"), 2]
    assert 0.85 < P[1, 0, 1] < 1.05


# ----------------------------------------------------------------------------------------- malformed files
def _lines(text: str) -> list[str]:
    return text.splitlines()


BROKEN = {
    "no_hierarchy": (lambda s: s.replace("HIERARCHY\n", ""), ":1:", "missing HIERARCHY"),
    "no_motion": (lambda s: s[: s.index("MOTION")], ":", "no MOTION section"),
    "no_motion_keyword": (lambda s: s.replace("MOTION\n", ""), ":21:", "missing MOTION keyword"),
    "bad_offset": (lambda s: s.replace("OFFSET 0 10 0", "OFFSET 0 1O 0"), ":8:", "bad number '1O'"),
    "bad_channel": (lambda s: s.replace("Xrotation Yrotation Zrotation", "Xrotation Yrot Zrotation"), ":9:",
                    "'Yrot' is not a channel name"),
    "bad_motion_number": (lambda s: s.replace("1 2 3 90", "1 2 x 90"), ":25:", "bad number 'x'"),
    "nan_motion": (lambda s: s.replace("1 2 3 90", "1 2 nan 90"), ":25:", "non-finite"),
    "short_frame": (lambda s: s.replace(" 45 2 90 3", " 45 2 90"), ":25:", "frame has 12 values"),
    "long_frame": (lambda s: s.replace(" 45 2 90 3", " 45 2 90 3 4"), ":25:", "frame has 14 values"),
    "extra_brace": (lambda s: s.replace("}\nMOTION", "}\n}\nMOTION"), ":21:", "unbalanced braces"),
    "missing_brace": (lambda s: s.replace("\t\t}\n\t}\n\tJOINT Arm", "\t\t}\n\tJOINT Arm"), ":",
                      "never closed"),
    "truncated_frames": (lambda s: "\n".join(_lines(s)[:-1]) + "\n", ":", "only 1 follow"),
    "truncated_header": (lambda s: "\n".join(_lines(s)[:14]) + "\n", ":15:", "'Hips' opened at line 2 is never"),
    "truncated_end_site": (lambda s: "\n".join(_lines(s)[:12]) + "\n", ":13:", "truncated file"),
    "bad_frames": (lambda s: s.replace("Frames: 2", "Frames: two"), ":22:", "bad frame count"),
    "bad_frame_time": (lambda s: s.replace("Frame Time: 0.5", "Frame Time: -1"), ":23:", "frame time"),
    "no_frame_time": (lambda s: s.replace("Frame Time: 0.5\n", ""), ":", "Frame Time:"),
    "no_offset": (lambda s: s.replace("\t\tOFFSET 10 0 0\n", ""), ":", "has no OFFSET"),
    "no_name": (lambda s: s.replace("JOINT Arm", "JOINT"), ":15:", "JOINT without a name"),
    "duplicate": (lambda s: s.replace("JOINT Arm", "JOINT Spine"), ":15:", "duplicate joint name"),
    "bad_keyword": (lambda s: s.replace("\t\tOFFSET 10 0 0", "\t\tOFSET 10 0 0"), ":17:", "unexpected 'OFSET'"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_malformed_files_name_file_line_and_problem(tmp_path, case):
    edit, where, problem = BROKEN[case]
    path = tmp_path / f"{case}.bvh"
    text = edit(SMALL)
    assert text != SMALL
    path.write_text(text)
    with pytest.raises(InvalidInputError) as exc:
        read_bvh(path)
    msg = str(exc.value)
    assert str(path) in msg and where in msg and problem in msg, msg


def test_unreadable_path_and_bad_scale(tmp_path):
    with pytest.raises(InvalidInputError, match="cannot read"):
        read_bvh(tmp_path / "missing.bvh")
    with pytest.raises(InvalidInputError, match="scale"):
        parse_bvh(SMALL, scale=0.0)


def test_bvh_dataclass_checks_its_shapes():
    bvh = parse_bvh(SMALL)
    with pytest.raises(InvalidInputError, match="expected"):
        bvh.replace_motion(np.zeros((3, 5)))
    with pytest.raises(InvalidInputError, match="no joint"):
        bvh.joint("Head")


# ----------------------------------------------------------------------------------------- export
def test_format_then_parse_is_the_identity():
    bvh = parse_bvh(SMALL, scale=0.1)
    again = parse_bvh(format_bvh(bvh, precision=9))
    assert again.names == bvh.names and again.parents == bvh.parents and again.channels == bvh.channels
    np.testing.assert_allclose(again.offsets, bvh.offsets, atol=1e-9)
    np.testing.assert_allclose(again.motion, bvh.motion, atol=1e-9)
    np.testing.assert_allclose(again.end_sites[1], bvh.end_sites[1], atol=1e-9)


def test_write_bvh_reproduces_our_forward_kinematics(s1, tmp_path):
    torch.manual_seed(3)
    lo, hi = s1.theta_min.double(), s1.theta_max.double()
    theta = lo + (hi - lo) * torch.rand(6, 54, dtype=torch.float64)
    theta[:, 0:3] = torch.randn(6, 3, dtype=torch.float64) * 0.5
    theta[:, 3:6] = torch.randn(6, 3, dtype=torch.float64)
    path = write_bvh(tmp_path / "ours.bvh", s1, theta, fps=25.0)
    bvh = read_bvh(path)
    assert bvh.num_joints == 24 and bvh.num_frames == 6 and math.isclose(bvh.fps, 25.0, rel_tol=1e-6)
    assert bvh.channels[0][:3] == ("Xposition", "Yposition", "Zposition")
    assert sorted(bvh.names[j] for j in bvh.end_sites) == sorted(
        ["head", "left_wrist", "right_wrist", "left_toes", "right_toes"])
    R, P = bvh_global(bvh)
    T = s1.forward_kinematics(theta)
    c = s1.joint_centers.double()
    ours = (T[..., :3, :3] @ c[..., None])[..., 0] + T[..., :3, 3]
    torch.testing.assert_close(P, ours, atol=1e-5, rtol=0)
    torch.testing.assert_close(R, T[..., :3, :3], atol=1e-6, rtol=0)
    # at rest (root at the origin) the toes' End Sites lie on the floor, the head's at the top of the head
    _, ends = bvh_rest_positions(bvh)
    lift = float(c[0, 1])
    assert abs(ends[bvh.joint("left_toes")][1] + lift - float(s1.template.vertices[:, 1].min())) < 1e-6
    assert abs(ends[bvh.joint("head")][1] + lift - float(s1.template.vertices[:, 1].max())) < 1e-6


def test_character_bvh_rejects_bad_theta(s1):
    with pytest.raises(InvalidInputError, match=r"\[T, 54\]"):
        character_bvh(s1, torch.zeros(3, 50), 25.0)
    with pytest.raises(InvalidInputError, match="non-finite"):
        character_bvh(s1, torch.full((2, 54), float("nan")), 25.0)
    with pytest.raises(InvalidInputError, match="fps"):
        character_bvh(s1, torch.zeros(2, 54), 0.0)


# ----------------------------------------------------------------------------------------- the clip library
def test_sequences_partition_the_shipped_clips():
    clips = mocap.shipped_clips()
    assert set(clips) == set(mocap.CLIPS)
    seqs = {k: set(mocap.sequence_clips(k)) for k in ("test_hmd", "train_nohmd", "train_hmd", "generic")}
    assert seqs["test_hmd"] == {"02_02", "05_11", "06_15", "02_06"}
    assert len(seqs["train_nohmd"]) == len(seqs["train_hmd"]) == 7
    union = set().union(*seqs.values())
    # protocol 1 partitions the first library (42 clips); the 60 clips added later are in none of its sequences
    assert len(union) == 42 and sum(len(v) for v in seqs.values()) == len(union) and union <= set(clips)
    assert len(clips) == 102
    assert not seqs["generic"] & seqs["test_hmd"]
    with pytest.raises(NotFoundError, match="known"):
        mocap.sequence_clips("test")


def test_library_readme_carries_the_acknowledgment():
    text = (mocap.mocap_dir() / "README.md").read_text()
    assert mocap.CMU_ACKNOWLEDGMENT in text
    assert "egoavatar studio import-mocap" in text
    assert all(f"| {c} |" in text for c in mocap.CLIPS)
    total = sum(p.stat().st_size for p in mocap.mocap_dir().iterdir())
    assert total < 12e6  # 102 clips, about 36 minutes of motion


@pytest.mark.parametrize("name", ["02_01", "16_01", "10_04", "60_01_scaled"])
def test_shipped_clips_load_by_name_and_match_the_source(name):
    clip = mocap.load_clip(name)
    info = mocap.CLIPS[name]
    assert math.isclose(clip.fps, 30.0, rel_tol=1e-9) and clip.motion.dtype == np.float64
    assert (clip.rest_frame is not None) == (info.folder == "cmu_mb")
    src = MOCAP / info.folder / f"{name}.bvh"
    if not src.is_file():
        pytest.skip("shared mocap not available for the comparison")
    bvh = read_bvh(src, scale=info.scale)
    motion = bvh.motion[1:] if clip.rest_frame is not None else bvh.motion
    step = round(info.fps / 30.0)
    expected = motion[::step]
    assert clip.num_frames == expected.shape[0]
    np.testing.assert_allclose(clip.motion, expected, atol=1e-4, rtol=1e-6)
    np.testing.assert_allclose(clip.offsets, bvh.offsets, atol=1e-6)
    assert clip.names == bvh.names and clip.channels == bvh.channels and clip.parents == bvh.parents
    if clip.rest_frame is not None:
        np.testing.assert_allclose(clip.rest_frame, bvh.motion[0], atol=1e-4)
    assert clip.meta["source_file"] == f"{info.folder}/{name}.bvh" and clip.meta["description"] == info.description


def test_import_clips_round_trip_and_load_paths(tmp_path):
    bvh_path = tmp_path / "tiny.bvh"
    bvh_path.write_text(SMALL)
    written = mocap.import_clips([bvh_path], tmp_path / "lib")
    assert [p.name for p in written] == ["tiny.npz"]
    assert mocap.CMU_ACKNOWLEDGMENT in (tmp_path / "lib" / "README.md").read_text()
    again = mocap.load_clip(written[0])
    direct = mocap.load_clip(bvh_path, scale=again.meta["scale_m_per_unit"])
    np.testing.assert_allclose(again.motion, direct.motion, atol=1e-6)
    assert again.meta["source_fps"] == 2.0 and again.meta["subsample"] == 1
    with pytest.raises(NotFoundError, match="shipped"):
        mocap.load_clip("99_99")
    with pytest.raises(NotFoundError):
        mocap.import_clips(tmp_path / "nothing")
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(InvalidInputError, match="not a readable"):
        mocap.load_clip(broken)


def test_guess_scale_recognises_the_units():
    bvh = parse_bvh(SMALL)
    assert mocap.guess_scale(bvh) in mocap._UNITS.values()
    if (MOCAP / "cmu_mb" / "02_01.bvh").is_file():
        assert mocap.guess_scale(read_bvh(MOCAP / "cmu_mb" / "02_01.bvh")) == mocap.CMU_UNIT
        assert mocap.guess_scale(read_bvh(MOCAP / "cmu_other" / "10_04.bvh")) == 0.01
        assert mocap.guess_scale(read_bvh(MOCAP / "cmu_other" / "60_01_scaled.bvh")) == 1.0
