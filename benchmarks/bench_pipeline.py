"""The distributed pipeline on this machine: frames/s and end-to-end latency (p50/p95/p99) for 1 and 4
concurrent sessions, lossless and live, with 1 and 2 replicas of every stage service, the real stages on
the committed sample clip; and the transport's own cost per frame from a pass-through run.

Every stage service is a process (`pipeline/topology.LocalStack`, the compose services) on a private
redis-server. Latency is capture (submit) time to the result read back by the client.
- lossless: every frame, at most ``--inflight`` frames in flight per session (as an upload's job runner);
- live: frames captured at ``--live-fps`` whatever happens downstream; the pipeline drops the stale ones
  (result code ``dropped``), latency is over the delivered frames;
- pass-through: the same services forwarding frames without models, one frame in flight (the latency is
  then the transport's: 4 hops, the result read, protobuf in and out) and all at once (frames/s).

Run: .venv/bin/python benchmarks/bench_pipeline.py [--frames 40] [--live-frames 100] [--live-fps 10]
     [--inflight 4] [--view 64] [--replicas 1,2] [--sessions 1,4] [--json out.json]"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from egoavatar.head_pose import read_head_pose_csv
from egoavatar.pipeline.client import ResultReader, result_header, submit
from egoavatar.pipeline.local_redis import redis_server
from egoavatar.pipeline.messages import STAGE_ORDER, ego_frame
from egoavatar.pipeline.topology import LocalStack
from egoavatar.pipeline.transport import RedisBus
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.video import read_video
from egoavatar.views import REST_ROOT, camera_to_proto, named_view

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"


class Clip:
    """The sample clip's frames (JPEG, as a client sends them) and headset poses, cycled."""

    def __init__(self, n: int, view: int):
        self.images = []
        for rgb, _fps in read_video(SAMPLE / "ego.mp4"):
            self.images.append(cv2.imencode(".jpg", rgb[:, :, ::-1])[1].tobytes())
            if len(self.images) == n:
                break
        self.h, self.w = rgb.shape[:2]
        self.poses = read_head_pose_csv(SAMPLE / "head_pose.csv")
        self.view = view

    def frame(self, session: str, seq: int, flow: int) -> pb.EgoFrame:
        k = seq % len(self.images)
        view = pb.VirtualCamera()
        camera_to_proto(named_view("front", REST_ROOT, seq, size=self.view), view)
        return ego_frame(self.images[k], "jpeg", self.w, self.h, self.poses[k], session_id=session, seq=seq,
                         avatar="s1", flow=flow, views=[view])


def run_session(url: str, clip: Clip, session: str, flow: int, frames: int, inflight: int, fps: float,
                timeout_s: float, out: list) -> None:
    """Submit one session's frames and read its results; appends (receive time, FrameResult) to ``out``."""
    bus = RedisBus.from_url(url)
    reader = ResultReader(bus, session)
    sent, t0, deadline = 0, time.time(), time.monotonic() + timeout_s
    while len(out) < frames and time.monotonic() < deadline:
        if flow == pb.LIVE:
            while sent < frames and time.time() >= t0 + sent / fps:
                submit(bus, clip.frame(session, sent, flow))
                sent += 1
            wait_ms = 50 if sent >= frames else max(1, int(1e3 * (t0 + sent / fps - time.time())))
        else:
            while sent < frames and sent - len(out) < inflight:
                submit(bus, clip.frame(session, sent, flow))
                sent += 1
            wait_ms = 50
        now_results = reader.poll(block_ms=min(wait_ms, 50))
        t = time.time()
        out.extend((t, r) for r in now_results)


def scenario(url: str, clip: Clip, name: str, sessions: int, flow: int, frames: int, inflight: int = 4,
             fps: float = 10.0, timeout_s: float = 900.0) -> dict:
    outs: list[list] = [[] for _ in range(sessions)]
    threads = [threading.Thread(target=run_session, args=(url, clip, f"{name}-{i}", flow, frames, inflight, fps,
                                                          timeout_s, outs[i])) for i in range(sessions)]
    t0 = time.time()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    results = [x for o in outs for x in o]
    wall = max((t for t, _ in results), default=time.time()) - t0
    ok = [(t, r) for t, r in results if r.WhichOneof("result") == "frame"]
    codes: dict[str, int] = {}
    for _, r in results:
        if r.WhichOneof("result") == "error":
            codes[r.error.code] = codes.get(r.error.code, 0) + 1
    lat = np.array([1e3 * (t - r.frame.header.capture_time) for t, r in ok])
    in_stages = np.array([1e3 * sum(s.end - s.start for s in r.frame.header.trace.spans) for _, r in ok])
    stage_ms = {s: [1e3 * (sp.end - sp.start) for _, r in ok for sp in r.frame.header.trace.spans if sp.stage == s]
                for s in STAGE_ORDER}
    wait_ms: dict[str, list[float]] = {s: [] for s in STAGE_ORDER}  # queued before each stage
    for _, r in ok:
        prev = r.frame.header.capture_time
        for sp in r.frame.header.trace.spans:
            wait_ms[sp.stage].append(1e3 * (sp.start - prev))
            prev = sp.end
    orders = all([result_header(r).seq for _, r in o] == list(range(len(o))) for o in outs)

    def pct(a, q):
        return round(float(np.percentile(a, q)), 1) if len(a) else None

    return {"sessions": sessions, "flow": "live" if flow == pb.LIVE else "lossless", "sent": sessions * frames,
            "results": len(results), "rendered": len(ok), "errors": codes, "in_order": orders,
            "seconds": round(wall, 2), "fps": round(len(ok) / wall, 2) if wall > 0 else None,
            "p50_ms": pct(lat, 50), "p95_ms": pct(lat, 95), "p99_ms": pct(lat, 99),
            "outside_stages_p50_ms": pct(lat - in_stages, 50) if len(ok) else None,
            "stage_mean_ms": {s: round(float(np.mean(v)), 1) for s, v in stage_ms.items() if v},
            "wait_mean_ms": {s: round(float(np.mean(v)), 1) for s, v in wait_ms.items() if v},
            **({"live_fps": fps} if flow == pb.LIVE else {"inflight_per_session": inflight})}


def start_stack(url: str, replicas: int, env: dict, logs: Path) -> tuple[LocalStack, float]:
    stack = LocalStack(url, replicas={s: replicas for s in STAGE_ORDER}, env=env, log_dir=logs,
                       services=list(STAGE_ORDER))
    t = time.perf_counter()
    stack.up(timeout_s=600)
    return stack, time.perf_counter() - t


def bench(a: argparse.Namespace) -> dict:
    clip = Clip(min(max(a.frames, a.live_frames), 300), a.view)
    out: dict = {"machine": {"cpus": os.cpu_count(), "loadavg_start": [round(x, 2) for x in os.getloadavg()]},
                 "config": {k: v for k, v in vars(a).items() if k != "json"}, "real": [], "passthrough": {}}
    logs = Path(a.log_dir or tempfile.mkdtemp(prefix="bench_pipeline_"))
    for replicas in a.replicas:
        with redis_server() as url:
            stack, startup = start_stack(url, replicas, {}, logs / f"real-{replicas}")
            with stack:
                # warm-up (JIT compilation, first inference), enough sessions to touch every replica
                scenario(url, clip, "warm", 2 * replicas, pb.LOSSLESS, 3)
                for sessions in a.sessions:
                    for flow in (pb.LOSSLESS, pb.LIVE):
                        name = f"r{replicas}-s{sessions}-{'live' if flow == pb.LIVE else 'lossless'}"
                        frames = a.live_frames if flow == pb.LIVE else a.frames
                        row = scenario(url, clip, name, sessions, flow, frames, a.inflight, a.live_fps)
                        row.update(replicas=replicas, startup_s=round(startup, 1))
                        out["real"].append(row)
                        print(json.dumps(row), flush=True)
    if a.passthrough_frames:
        env = {"EGOAVATAR_PASSTHROUGH": "1"}
        with redis_server() as url:
            stack, _ = start_stack(url, 1, env, logs / "passthrough")
            with stack:
                scenario(url, clip, "pwarm", 1, pb.LOSSLESS, 20, inflight=1)
                seq = scenario(url, clip, "p-seq", 1, pb.LOSSLESS, a.passthrough_frames, inflight=1)
                sat = scenario(url, clip, "p-sat", 1, pb.LOSSLESS, 2 * a.passthrough_frames, inflight=10**6)
        out["passthrough"] = {"one_in_flight": seq, "all_at_once": sat}
        print(json.dumps(out["passthrough"]), flush=True)
    out["machine"]["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    out["logs"] = str(logs)
    return out


def markdown(res: dict) -> str:
    lines = ["| replicas per stage | sessions | flow | rendered / sent | frames/s | p50 ms | p95 ms | p99 ms | dropped |"
             " outside stages p50 ms |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["real"]:
        lines.append(f"| {r['replicas']} | {r['sessions']} | {r['flow']} | {r['rendered']} / {r['sent']} | {r['fps']} |"
                     f" {r['p50_ms']} | {r['p95_ms']} | {r['p99_ms']} | {r['errors'].get('dropped', 0)} |"
                     f" {r['outside_stages_p50_ms']} |")
    p = res.get("passthrough")
    if p:
        s, t = p["one_in_flight"], p["all_at_once"]
        lines += ["", "| pass-through (transport only), 1 replica | frames | frames/s | p50 ms | p95 ms | p99 ms |",
                  "|---|---|---|---|---|---|",
                  f"| one frame in flight | {s['rendered']} | {s['fps']} | {s['p50_ms']} | {s['p95_ms']} | {s['p99_ms']} |",
                  f"| all frames at once | {t['rendered']} | {t['fps']} | {t['p50_ms']} | {t['p95_ms']} | {t['p99_ms']} |"]
    if res["real"]:
        lines += ["", "| replicas | sessions | flow | " + " | ".join(f"{s} ms" for s in STAGE_ORDER) + " |",
                  "|---|---|---|" + "---|" * len(STAGE_ORDER)]
        for r in res["real"]:
            lines.append(f"| {r['replicas']} | {r['sessions']} | {r['flow']} | "
                         + " | ".join(str(r["stage_mean_ms"].get(s, "")) for s in STAGE_ORDER) + " |")
    m = res["machine"]
    lines += ["", f"{m['cpus']} CPUs; load average (1, 5, 15 min) {m['loadavg_start']} at the start, "
              f"{m['loadavg_end']} at the end"]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40, help="lossless frames per session")
    ap.add_argument("--live-frames", type=int, default=100, help="live frames per session")
    ap.add_argument("--live-fps", type=float, default=10.0, help="live capture rate per session")
    ap.add_argument("--inflight", type=int, default=4, help="lossless frames in flight per session")
    ap.add_argument("--view", type=int, default=64, help="output view size (pixels, square)")
    ap.add_argument("--replicas", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2])
    ap.add_argument("--sessions", type=lambda s: [int(x) for x in s.split(",")], default=[1, 4])
    ap.add_argument("--passthrough-frames", type=int, default=200, help="0: skip the pass-through run")
    ap.add_argument("--log-dir", default=None, help="service logs (default: a temporary directory)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    a = ap.parse_args()
    t = time.perf_counter()
    res = bench(a)
    res["total_s"] = round(time.perf_counter() - t, 1)
    print(markdown(res))
    print(f"total {res['total_s']} s")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
