"""Gateway: upload-to-result time for the sample clip, and live glass-to-glass latency (p50/p95/p99) and
dropped frames for 1 and 4 concurrent headset sessions, through `egoavatar stack up` (every service a
process), after a warm-up session (the stages load their models on the first frame). Two topologies: ``passthrough`` (the stages forward frames without models: the gateway,
Redis transport and clients alone) and ``real`` (the committed S1 models in every stage).

Run: .venv/bin/python benchmarks/bench_gateway.py [--stages passthrough|real|both] [--runs 3] [--real-runs 1]
     [--frames 300] [--sessions 1,4] [--replicas geometry=2,render=2] [--json out.json]"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from clients.headset import stream
from clients.rest import EgoAvatarClient
from egoavatar.head_pose import read_head_pose_csv
from egoavatar.pipeline.topology import stack_process

ROOT = Path(__file__).resolve().parents[1]

SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
TOKEN = "bench-token-0001"
FRAMES = 300  # the sample clip, 320x256 at 25 fps


def load() -> list[float]:
    """The 1, 5 and 15 minute load averages, as `uptime` prints them."""
    return [round(x, 2) for x in os.getloadavg()]


def upload_to_result(url: str, runs: int, out: Path) -> dict:
    """Upload the sample with its head-pose track, wait, download the MP4; wall clock on the client."""
    times, server = [], []
    with EgoAvatarClient(url, TOKEN) as c:
        for i in range(runs):
            t = time.perf_counter()
            job_id = c.upload(SAMPLE / "ego.mp4", SAMPLE / "head_pose.csv")
            job = c.wait(job_id, timeout_s=1800, poll_s=0.1)
            if job["state"] != "done":
                raise SystemExit(f"job failed: {job['error']}")
            c.download(job_id, "video", out / f"bench_{i}.mp4")
            times.append(time.perf_counter() - t)
            server.append(job["timings"])
            c.delete(job_id)
    med = float(np.median(times))
    stages = {k: round(float(np.median([s["stages"][k]["mean_ms"] for s in server])), 1) for k in server[0]["stages"]}
    return {"frames": FRAMES, "runs": runs, "seconds_median": round(med, 2), "seconds_min": round(min(times), 2),
            "fps": round(FRAMES / med, 1), "stage_mean_ms": stages,
            "pipeline_latency_p50_ms": round(float(np.median([s["end_to_end"]["p50_ms"] for s in server])), 1),
            "pipeline_latency_p95_ms": round(float(np.median([s["end_to_end"]["p95_ms"] for s in server])), 1)}


def live(grpc: str, sessions: int, frames: int) -> dict:
    """``sessions`` headsets at once, each streaming the sample at 25 fps in LIVE flow."""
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
    pct = {f"p{q}_ms": round(float(np.percentile(lat, q)), 1) if lat.size else None for q in (50, 95, 99)}
    sent, delivered = int(sum(r.sent for r in results)), int(sum(r.delivered for r in results))
    return {"sessions": sessions, "frames_per_session": frames, "fps_in_per_session": 25, **pct, "sent": sent,
            "delivered": delivered, "dropped": int(sum(r.dropped for r in results)),
            # where: the gateway (before any stage's work) or a stage (the stages before it worked for nothing)
            "dropped_at": dict(sum((r.dropped_at for r in results), Counter())),
            "fps_out_per_session": round(float(np.mean([r.summary()["fps_out"] for r in results])), 2),
            # fairness: every session's rendered frames/s, and the lowest over the highest
            "fps_out_sessions": [round(float(r.summary()["fps_out"]), 2) for r in results],
            "fps_out_min_over_max": round(min(r.summary()["fps_out"] for r in results)
                                          / max(max(r.summary()["fps_out"] for r in results), 1e-9), 3),
            "other_errors": int(sum(sum(v for k, v in r.errors.items() if k != "dropped") for r in results))}


def warm_up(grpc: str, frames: int = 20) -> dict:
    """The stage services load their models on a session's first frame; measure that once, then the steady state."""
    t = time.perf_counter()
    stats = stream(grpc, TOKEN, SAMPLE / "ego.mp4", max_frames=frames, realtime=False, lossless=True)
    return {"frames": frames, "seconds": round(time.perf_counter() - t, 2), "delivered": stats.delivered}


def run_topology(kind: str, runs: int, frames: int, sessions: list[int], replicas: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp, stack_process(Path(tmp) / "logs", {"bench": TOKEN},
                                                             passthrough=kind == "passthrough", replicas=replicas,
                                                             timeout_s=600) as stack:
        res: dict = {"stages": kind, "replicas": replicas or "1 each", "load_before": load()}
        res["warm_up"] = warm_up(stack.grpc_target)
        res["upload"] = upload_to_result(stack.url, runs, Path(tmp))
        res["upload"]["load_after"] = load()
        res["live"] = []
        for n in sessions:
            r = live(stack.grpc_target, n, frames)
            r["load_after"] = load()
            res["live"].append(r)
    return res


def table(results: list[dict]) -> str:
    rows = ["| stages | measurement | result | load (1 min) |", "|---|---|---|---|"]
    for res in results:
        u, kind, w = res["upload"], res["stages"], res["warm_up"]
        rows.append(f"| {kind} | first {w['frames']} frames after start (models load), LOSSLESS as fast as possible | "
                    f"{w['seconds']} s | {res['load_before'][0]} |")
        stages = ", ".join(f"{k} {v}" for k, v in u["stage_mean_ms"].items())
        rows.append(f"| {kind} | upload → MP4 downloaded, sample ({u['frames']} frames, 320×256, front view 256²) | "
                    f"{u['seconds_median']} s median of {u['runs']} ({u['fps']} frames/s; pipeline latency p50 "
                    f"{u['pipeline_latency_p50_ms']} ms, p95 {u['pipeline_latency_p95_ms']} ms; stage means ms: {stages}) | "
                    f"{u['load_after'][0]} |")
        for r in res["live"]:
            rows.append(f"| {kind} | live, {r['sessions']} session(s) × {r['frames_per_session']} frames at 25 fps | "
                        f"glass-to-glass p50 {r['p50_ms']} ms, p95 {r['p95_ms']} ms, p99 {r['p99_ms']} ms; rendered "
                        f"{r['delivered']}/{r['sent']} ({r['fps_out_per_session']} frames/s per session"
                        + (f": {', '.join(map(str, r['fps_out_sessions']))}, lowest/highest "
                           f"{r['fps_out_min_over_max']}" if r["sessions"] > 1 else "")
                        + f"), dropped {r['dropped']} ("
                        + ", ".join(f"{k} {v}" for k, v in sorted(r.get('dropped_at', {}).items())) + f") | {r['load_after'][0]} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stages", choices=["passthrough", "real", "both"], default="both")
    ap.add_argument("--runs", type=int, default=3, help="upload runs with pass-through stages")
    ap.add_argument("--real-runs", type=int, default=1, help="upload runs with the real stages")
    ap.add_argument("--frames", type=int, default=FRAMES, help="frames per live session")
    ap.add_argument("--sessions", default="1,4", help="concurrent live sessions to measure, comma-separated")
    ap.add_argument("--replicas", default="", help="stage replicas for the real topology, e.g. geometry=2,render=2")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    sessions = [int(n) for n in a.sessions.split(",") if n.strip()]
    kinds = ["passthrough", "real"] if a.stages == "both" else [a.stages]
    results = [run_topology(k, a.runs if k == "passthrough" else a.real_runs, a.frames, sessions,
                            a.replicas if k == "real" else "") for k in kinds]
    out = {"machine": {"cpus": os.cpu_count(), "load_at_end": load()}, "results": results}
    json.dump(out, sys.stdout, indent=1)
    print("\n\n" + table(results))
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
