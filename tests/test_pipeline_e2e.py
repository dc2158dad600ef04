"""The acceptance run: Redis plus one process per real stage service, the committed sample clip in,
exactly one rendered frame per input frame out, in order."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from redis_server import redis_server
from test_pipeline_services import sample_frames

from egoavatar.bundle import AvatarBundle
from egoavatar.pipeline.client import ResultReader, result_header, submit
from egoavatar.pipeline.messages import ego_frame
from egoavatar.pipeline.topology import LocalStack
from egoavatar.pipeline.transport import RedisBus
from egoavatar.studio.capture import read_head_pose_csv
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.views import camera_to_proto, named_view

ROOT = Path(__file__).resolve().parents[1]
N = 30
pytestmark = pytest.mark.slow


def test_sample_clip_through_the_real_stage_services(tmp_path):
    components = AvatarBundle.open("s1").manifest["components"]
    assert {"pose_detector", "gaussian_predictor", "ik", "character"} <= set(components), components
    images = sample_frames(N)
    poses = read_head_pose_csv(ROOT / "assets" / "samples" / "s1_test_hmd" / "head_pose.csv")
    env = {"EGOAVATAR_LEASE_MS": "2000", "EGOAVATAR_BLOCK_MS": "50", "EGOAVATAR_GAP_TIMEOUT_S": "120"}
    with redis_server() as url, LocalStack(url, env=env, log_dir=tmp_path, services=["pose", "ik", "geometry", "render"]) as stack:
        stack.up(timeout_s=300)
        bus = RedisBus.from_url(url)
        t0 = time.time()
        for i, img in enumerate(images):
            view = pb.VirtualCamera()
            camera_to_proto(named_view("front", np.array([0.0, 0.9, 0.0]), i, size=96), view)
            submit(bus, ego_frame(img, "jpeg", 320, 256, poses[i], session_id="e2e", seq=i, avatar="s1", views=[view]))
        res = ResultReader(bus, "e2e").collect(N, 600)
        elapsed = time.time() - t0
    assert [result_header(r).seq for r in res] == list(range(N))
    errors = [r.error.message for r in res if r.WhichOneof("result") == "error"]
    assert not errors, errors[:3]
    for r in res:
        img = cv2.imdecode(np.frombuffer(r.frame.views[0].image, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (96, 96, 3) and img.mean() > 1.0  # a real render, not an empty frame
        assert [s.stage for s in r.frame.header.trace.spans] == ["pose", "ik", "geometry", "render"]
        assert len(r.frame.theta) == 54 and r.frame.num_vertices > 4000
    print(f"{N} frames through the real services in {elapsed:.1f} s")
