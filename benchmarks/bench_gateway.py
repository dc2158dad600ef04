"""Gateway: upload-to-result time for the sample clip, and live glass-to-glass latency (p50/p95/p99) for 1 and
4 concurrent headset sessions, through `egoavatar stack up --passthrough` (every service a process; the
stages forward frames without models, so this measures the gateway, Redis transport and clients only).

Run: .venv/bin/python benchmarks/bench_gateway.py [--runs 3] [--frames 300] [--json out.json]"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.headset import stream  # noqa: E402
from clients.rest import EgoAvatarClient  # noqa: E402
from egoavatar.pipeline.topology import free_port  # noqa: E402
from egoavatar.studio.capture import read_head_pose_csv  # noqa: E402

SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
TOKEN = "bench-token-0001"


def start_stack(logs: Path) -> tuple[subprocess.Popen, str, str]:
    port, grpc_port = free_port(), free_port()
    proc = subprocess.Popen([sys.executable, "-m", "egoavatar.cli.stack", "up", "--port", str(port), "--grpc-port",
                             str(grpc_port), "--token", f"bench:{TOKEN}", "--passthrough", "--log-dir", str(logs)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    if not re.match(r"gateway: http://127\.0\.0\.1:\d+", line):
        proc.kill()
        raise SystemExit(f"stack did not start (logs in {logs})")
    return proc, line.split()[1], f"127.0.0.1:{grpc_port}"


def upload_to_result(url: str, runs: int, out: Path) -> dict:
    times, server = [], []
    with EgoAvatarClient(url, TOKEN) as c:
        for i in range(runs):
            t = time.perf_counter()
            job_id = c.upload(SAMPLE / "ego.mp4", SAMPLE / "head_pose.csv")
            job = c.wait(job_id, poll_s=0.1)
            c.download(job_id, "video", out / f"bench_{i}.mp4")
            times.append(time.perf_counter() - t)
            server.append(job["timings"]["end_to_end"])
            c.delete(job_id)
    return {"frames": 300, "runs": runs, "seconds_median": round(float(np.median(times)), 2),
            "seconds_min": round(min(times), 2), "fps": round(300 / float(np.median(times)), 1),
            "pipeline_latency_p50_ms": round(float(np.median([s["p50_ms"] for s in server])), 1),
            "pipeline_latency_p95_ms": round(float(np.median([s["p95_ms"] for s in server])), 1)}


def live(grpc: str, sessions: int, frames: int) -> dict:
    poses = read_head_pose_csv(SAMPLE / "head_pose.csv")
    results: list = [None] * sessions

    def one(i: int) -> None:
        results[i] = stream(grpc, TOKEN, SAMPLE / "ego.mp4", poses, max_frames=frames, views=("front",))

    threads = [threading.Thread(target=one, args=(i,)) for i in range(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lat = np.concatenate([r.latencies_ms for r in results])
    return {"sessions": sessions, "frames_per_session": frames, "fps_per_session": 25,
            "p50_ms": round(float(np.percentile(lat, 50)), 1), "p95_ms": round(float(np.percentile(lat, 95)), 1),
            "p99_ms": round(float(np.percentile(lat, 99)), 1), "delivered": int(sum(r.delivered for r in results)),
            "dropped": int(sum(r.dropped for r in results)), "sent": int(sum(r.sent for r in results))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        proc, url, grpc = start_stack(Path(tmp))
        try:
            res = {"upload": upload_to_result(url, a.runs, Path(tmp)),
                   "live": [live(grpc, 1, a.frames), live(grpc, 4, a.frames)]}
        finally:
            proc.terminate()
            proc.wait(30)
    json.dump(res, sys.stdout, indent=1)
    print()
    u = res["upload"]
    print("\n| measurement | result |\n|---|---|")
    print(f"| upload → MP4 downloaded, sample (300 frames, 320×256) | {u['seconds_median']} s median of {u['runs']} "
          f"({u['fps']} frames/s; pipeline latency p50 {u['pipeline_latency_p50_ms']} ms, p95 {u['pipeline_latency_p95_ms']} ms) |")
    for r in res["live"]:
        print(f"| live, {r['sessions']} session(s) × {r['frames_per_session']} frames at 25 fps | p50 {r['p50_ms']} ms, "
              f"p95 {r['p95_ms']} ms, p99 {r['p99_ms']} ms; dropped {r['dropped']}/{r['sent']} |")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
