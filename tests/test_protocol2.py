"""Issue #22: protocol 2's split (no clip both trained and tested on) and parted captures (shards, phases, resume)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from egoavatar.bundle import AvatarBundle
from egoavatar.dataset import StudioDataset, full_rate_sequences, interleave
from egoavatar.errors import InvalidInputError, NotFoundError
from egoavatar.head_pose import read_head_pose_csv
from egoavatar.studio.capture import CaptureConfig, sequence_motion
from egoavatar.studio.generic import plan_people
from egoavatar.studio.mocap import (
    CLIPS,
    PRIOR_SPLIT,
    PROTOCOL2_TEST,
    SEQUENCES,
    all_test_clips,
    protocol_sequences,
    sequence_clips,
)
from egoavatar.studio.parts import INDEX, capture_parts, finished_parts, merge_full_rate, plan_parts


def test_protocol_2_trains_on_no_test_clip_and_covers_every_training_category():
    p2 = protocol_sequences(2)
    test = set(p2["test_hmd"])
    assert len(test) >= 12 and test == set(PROTOCOL2_TEST)
    held = all_test_clips() | {c for v in PRIOR_SPLIT.values() for c in v}
    for seq in ("train_hmd", "train_nohmd", "generic"):
        assert not set(p2[seq]) & held, seq
    # no protocol-1 generic clip is a protocol-2 test clip (the committed generic detector saw them)
    assert not set(SEQUENCES["generic"]) & test
    category = lambda c: CLIPS[c].description.split(" - ")[0].split(",")[0].split("/")[0]  # noqa: E731
    # from the training categories; protocol 1's 02_06 (bend over, scoop) is the library's only clip of its kind
    assert {category(c) for c in test - {"02_06"}} <= {category(c) for c in p2["train_hmd"]}
    assert set(p2["train_hmd"]) | held == set(CLIPS)  # the whole library is used
    # protocol 1 is unchanged
    assert sequence_clips("train_hmd", 1) == SEQUENCES["train_hmd"] == sequence_clips("train_hmd")
    with pytest.raises(InvalidInputError, match="protocol"):
        protocol_sequences(3)
    with pytest.raises(NotFoundError):
        sequence_clips("nope", 2)


def test_the_protocol_2_generic_pool_draws_people_from_the_whole_training_library():
    """`studio generic --protocol 2`: the people's clips (and the arms' donor clips) come from protocol 2's pool,
    never a test or prior clip; protocol 1's people are unchanged."""
    p2 = plan_people(200, seed=0, protocol=2)
    used = {c for p in p2 for c in (*p.clips, *p.donor_clips)}
    assert used <= set(protocol_sequences(2)["generic"]) and not used & set(PROTOCOL2_TEST)
    assert len(used) > len(SEQUENCES["generic"])  # more motions than protocol 1's 24-clip pool
    assert [p.clips for p in plan_people(5, 0)] == [p.clips for p in plan_people(5, 0, protocol=1)]
    assert {c for p in plan_people(50, 0) for c in p.clips} <= set(SEQUENCES["generic"])


def test_parts_cover_every_frame_once_with_the_first_phase_first():
    plans = plan_parts({"a": 1200, "b": 300, "c": 1}, chunk=500, phases=2)
    assert [p.index for p in plans] == list(range(len(plans)))
    half = len(plans) // 2
    assert {p.phase for p in plans[:half]} == {0} and {p.phase for p in plans[half:]} == {1}
    for clip, n in (("a", 1200), ("b", 300)):
        frames = sorted(f for p in plans if p.clip == clip for f in range(p.start + p.phase, p.start + p.frames, 2))
        assert frames == list(range(n))
    assert all(p.frames <= 500 for p in plans) and len({p.name for p in plans}) == len(plans)
    # both phases of a chunk share its cloth seed (one simulation, interleaved frames)
    assert {(p.clip, p.start): p.chunk for p in plans[:half]} == {(p.clip, p.start): p.chunk for p in plans[half:]}
    with pytest.raises(InvalidInputError):
        plan_parts({"a": 10}, chunk=3, phases=2)


@pytest.mark.slow
def test_a_sharded_parted_capture_resumes_and_indexes_itself(tmp_path):
    cfg = CaptureConfig(subject="s1", sequence="train_hmd", motion=["09_01"], views="0", workers=1)
    out = tmp_path / "p2"
    later = capture_parts(cfg, out, chunk=30, phases=2, shard=(0, 2), phase=1)  # a later phase before the first
    assert later["this_shard"]["recorded_frames"] > 0
    assert {p.name.rsplit("_", 1)[1] for p in finished_parts(out)} == {"p1"}
    with pytest.raises(InvalidInputError, match="every phase"):
        full_rate_sequences(out)  # no chunk at 25 fps yet
    first = capture_parts(cfg, out, chunk=30, phases=2, shard=(0, 2))
    assert first["this_shard"]["recorded_frames"] > 0 and not (out / INDEX).exists()  # shard 1 still missing
    done = {p.name for p in finished_parts(out)}
    index = capture_parts(cfg, out, chunk=30, phases=2, shard=(1, 2))
    assert (out / INDEX).is_file() and json.loads((out / INDEX).read_text())["parts"] == index["parts"]
    again = capture_parts(cfg, out, chunk=30, phases=2, shard=(0, 2))  # resume: nothing left to record
    assert again["this_shard"]["recorded_frames"] == 0 and done <= {p.name for p in finished_parts(out)}
    metas = [json.loads((p / "dataset.json").read_text()) for p in finished_parts(out)]
    assert sum(m["frames"] for m in metas) == index["frames"]  # every 25 fps frame recorded exactly once
    # the phases of each chunk interleave back into its 25 fps motion
    theta = np.asarray(sequence_motion(AvatarBundle.open("s1").character(), ["09_01"])[0])
    chunks = full_rate_sequences(out)
    assert sum(len(g) for g in chunks) == len(metas) and all(len(g) == 2 for g in chunks)
    for group in chunks:
        start = int(group[0].name.split("_")[-2])
        full = interleave([StudioDataset(p).motion()["theta"] for p in group])
        np.testing.assert_allclose(full, theta[start:start + len(full)], atol=1e-5)
    with pytest.raises(InvalidInputError, match="shard"):
        capture_parts(cfg, out, shard=(2, 2))
    with pytest.raises(InvalidInputError, match="phase"):
        capture_parts(cfg, out, chunk=30, phases=2, phase=2)
    # merged into one 25 fps studio dataset (what eval paper reads), chunk after chunk
    merged = merge_full_rate(out, tmp_path / "merged")
    ds = StudioDataset(tmp_path / "merged")
    assert ds.frames == merged["frames"] == index["frames"] and ds.meta["stride"] == 1
    np.testing.assert_allclose(ds.motion()["theta"], theta[:ds.frames], atol=1e-5)  # one clip: its chunks in order
    assert len(ds.meshes()["body_vertices"]) == ds.frames and len(read_head_pose_csv(tmp_path / "merged" / "head_pose.csv")) == ds.frames
    group = chunks[0]
    np.testing.assert_array_equal(ds.labels("ego", 1), StudioDataset(group[1]).labels("ego", 0))  # phase 1's first
    assert full_rate_sequences(tmp_path / "merged") == [[tmp_path / "merged"]]
    # its chunks are separate stretches of motion (the evaluations start each stream afresh there)
    starts = np.cumsum([0] + [sum(StudioDataset(p).frames for p in g) for g in chunks]).tolist()
    assert [(s.start, s.stop) for s in ds.segments] == list(itertools.pairwise(starts))
    assert StudioDataset(group[0]).segments == [slice(0, StudioDataset(group[0]).frames)]
    with pytest.raises(InvalidInputError, match="not empty"):
        merge_full_rate(out, tmp_path / "merged")
    # --chunks: only the chunks a stopped capture did not reach (here chunk 1 of phase 0 alone)
    rest = capture_parts(cfg, tmp_path / "rest", chunk=30, phases=2, phase=0, chunks=(1, 2))
    plan = next(p for p in plan_parts({"09_01": len(theta)}, 30, 2) if p.chunk == 1 and p.phase == 0)
    assert [p.name for p in finished_parts(tmp_path / "rest")] == [plan.name]
    assert rest["this_shard"]["recorded_frames"] == plan.recorded
    with pytest.raises(InvalidInputError, match="chunks"):
        capture_parts(cfg, out, chunk=30, phases=2, chunks=(3, 3))
