"""Live before batch (issue #26): one headset streaming the sample at 25 fps (LIVE flow) through `egoavatar stack up`
with the real S1 stages, alone and while two tenants' REST jobs (the sample clip, 300 frames each) run; delivered
frames/s and glass-to-glass latency (p50 / p95) of the headset in each case.

Run: .venv/bin/python benchmarks/bench_reliability.py [--frames 100] [--passthrough] [--json out.json]"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from clients.headset import stream
from clients.rest import EgoAvatarClient
from egoavatar.head_pose import read_head_pose_csv
from egoavatar.pipeline.topology import stack_process

ROOT = Path(__file__).resolve().parents[1]

SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
TOKENS = {"headset": "tokH-bench-reliability-0001", "tenantA": "tokA-bench-reliability-0002",
          "tenantB": "tokB-bench-reliability-0003"}


def live(grpc: str, frames: int) -> dict:
    poses = read_head_pose_csv(SAMPLE / "head_pose.csv")
    s = stream(grpc, TOKENS["headset"], SAMPLE / "ego.mp4", poses, max_frames=frames, views=("front",))
    lat = np.asarray(s.latencies_ms)
    return {"sent": s.sent, "delivered": s.delivered, "dropped": s.dropped, "fps_out": s.summary()["fps_out"],
            "p50_ms": round(float(np.percentile(lat, 50)), 1) if lat.size else None,
            "p95_ms": round(float(np.percentile(lat, 95)), 1) if lat.size else None, "load": list(os.getloadavg())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100, help="frames the headset streams per measurement")
    ap.add_argument("--passthrough", action="store_true", help="model-free stages (the transport alone)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    out: dict = {"stages": "passthrough" if args.passthrough else "real S1", "frames": args.frames}
    with tempfile.TemporaryDirectory() as tmp, stack_process(Path(tmp) / "logs", TOKENS, passthrough=args.passthrough,
                                                             timeout_s=900) as st:
        t = time.perf_counter()
        stream(st.grpc_target, TOKENS["headset"], SAMPLE / "ego.mp4", max_frames=20, realtime=False, lossless=True)
        out["warm_up_s"] = round(time.perf_counter() - t, 1)
        out["alone"] = live(st.grpc_target, args.frames)
        clients = [EgoAvatarClient(st.url, TOKENS[t]) for t in ("tenantA", "tenantB")]
        jobs = [c.upload(SAMPLE / "ego.mp4", SAMPLE / "head_pose.csv") for c in clients]
        deadline = time.monotonic() + 120
        while min(c.job(j)["frames_done"] for c, j in zip(clients, jobs, strict=True)) == 0:
            if time.monotonic() > deadline:
                raise SystemExit("the REST jobs did not start")
            time.sleep(0.2)
        before = [c.job(j)["frames_done"] for c, j in zip(clients, jobs, strict=True)]
        t = time.perf_counter()
        out["with_two_rest_jobs"] = live(st.grpc_target, args.frames)
        wall = time.perf_counter() - t
        after = [c.job(j) for c, j in zip(clients, jobs, strict=True)]
        out["rest_frames_per_s_meanwhile"] = [round((a["frames_done"] - b) / wall, 2)
                                              for a, b in zip(after, before, strict=True)]
        out["rest_states_after"] = [a["state"] for a in after]
        for c, j in zip(clients, jobs, strict=True):
            c.delete(j)
            c.close()
        out["alone_again"] = live(st.grpc_target, args.frames)
    a, b = out["alone"], out["with_two_rest_jobs"]
    out["fps_ratio"] = round(b["fps_out"] / a["fps_out"], 2) if a["fps_out"] else None
    out["p95_ratio"] = round(b["p95_ms"] / a["p95_ms"], 2) if a["p95_ms"] and b["p95_ms"] else None
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
