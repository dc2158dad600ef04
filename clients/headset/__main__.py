"""`python -m clients.headset` (console script egoavatar-headset): stream a video or camera to Headset.Stream.

  egoavatar-headset --target 127.0.0.1:50051 --token TOKEN ego.mp4 --head-pose head_pose.csv --out frames/
  egoavatar-headset --camera 0 --frames 500 ...
Prints latency percentiles (capture to result, client clock) and dropped-frame counts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import grpc

from clients.headset.client import stream
from egoavatar.errors import InvalidInputError
from egoavatar.head_pose import read_head_pose_csv


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="egoavatar-headset", description="egoavatar headset client (gRPC)")
    ap.add_argument("video", nargs="?", type=Path, help="video file (or use --camera)")
    ap.add_argument("--camera", type=int, default=None, help="camera device index instead of a file")
    ap.add_argument("--target", default=os.environ.get("EGOAVATAR_HEADSET", "127.0.0.1:50051"), help="gateway host:port")
    ap.add_argument("--token", default=os.environ.get("EGOAVATAR_TOKEN", ""))
    ap.add_argument("--head-pose", type=Path, default=None, help="head_pose.csv (else the gateway assumes a static pose)")
    ap.add_argument("--avatar", default="s1")
    ap.add_argument("--views", default="front", help="named views, comma-separated: front, orbit, ego")
    ap.add_argument("--preset", default="realtime", choices=["realtime", "quality"])
    ap.add_argument("--fps", type=float, default=None, help="send rate (default: the video's native rate)")
    ap.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    ap.add_argument("--fast", action="store_true", help="send as fast as possible instead of at the frame rate")
    ap.add_argument("--lossless", action="store_true", help="LOSSLESS flow (no dropping; back-pressure instead)")
    ap.add_argument("--out", type=Path, default=None, help="write returned frames here as JPEG")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if not a.token:
        print("error: no token (--token or EGOAVATAR_TOKEN)", file=sys.stderr)
        return 2
    if (a.video is None) == (a.camera is None):
        print("error: give a video file or --camera N", file=sys.stderr)
        return 2
    poses = None
    try:
        if a.head_pose is not None:
            poses = read_head_pose_csv(a.head_pose)
        stats = stream(a.target, a.token, a.camera if a.camera is not None else a.video, poses, a.avatar,
                       tuple(v.strip() for v in a.views.split(",") if v.strip()), a.preset, a.fps, a.frames,
                       realtime=not a.fast, out_dir=a.out, lossless=a.lossless)
    except grpc.RpcError as exc:
        print(f"error: {exc.code().name}: {exc.details()}", file=sys.stderr)
        return 1
    except (OSError, InvalidInputError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    s = stats.summary()
    if a.json:
        print(json.dumps(s, indent=1))
    else:
        lat = s["latency"]
        print(f"session {s['session']}: sent {s['sent']}, received {s['received']}, rendered {s['delivered']}, "
              f"dropped {s['dropped']}, other errors {sum(v for k, v in s['errors'].items() if k != 'dropped')}")
        print(f"latency (capture -> result): p50 {lat['p50_ms']} ms, p95 {lat['p95_ms']} ms, p99 {lat['p99_ms']} ms; "
              f"{s['fps_out']} rendered frames/s")
        print("stage means (ms): " + ", ".join(f"{k} {v}" for k, v in s["stage_mean_ms"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
