"""Studio throughput: frames/s for ego-only and for all 37 dome views at 512² (both cores); the ego camera's pixel
rays, first call (the fisheye's iterative inverse) and later calls (cached per intrinsics), CPU ms.

Run: make bench  (or .venv/bin/python benchmarks/bench_studio.py)"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from egoavatar.cameras import Camera, _camera_rays
from egoavatar.headset import ego_camera
from egoavatar.studio.capture import CaptureConfig, capture


def run(views: str, size: int, frames: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        t = time.perf_counter()
        meta = capture(CaptureConfig(subject="s1", sequence="test_hmd", motion=["02_01"], frames=frames, views=views,
                                     size=size, workers=2), out)
        total = time.perf_counter() - t
        size_mb = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6
    return {"views": len(meta["views"]) + 1, "size": size, "frames": frames, "render_fps": frames / meta["seconds"]["render"],
            "end_to_end_fps": frames / total, "mb_per_frame": size_mb / frames}


def ego_rays(scale: float = 0.25, calls: int = 10) -> dict:
    e = ego_camera(scale)
    cams = [Camera("ego", e.model, e.width, e.height, e.K, e.world_to_camera, e.D, e.fov_deg) for _ in range(calls)]
    _camera_rays.cache_clear()  # the first call is cold
    ms = []
    for cam in cams:
        t = time.process_time()
        cam.pixel_rays()
        ms.append(1e3 * (time.process_time() - t))
    return {"size": [e.width, e.height], "first_ms": ms[0], "later_ms": sum(ms[1:]) / (calls - 1)}


def main() -> None:
    res = {"ego_rays": ego_rays(), "ego_only": run("0", 512, 40), "dome37_512": run("all", 512, 6)}
    json.dump(res, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
