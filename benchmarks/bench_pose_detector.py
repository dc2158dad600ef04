"""EgoPoseDetector speed: ONNX (onnxruntime, CPU) ms per 256² frame at 1 and 2 threads, and the full detect().

``onnx_ms_256_t1`` is one network pass; ``flip_ms_256_t1`` the flip test's (the crop and its mirror as one
batch of two, merged: what ``detect`` runs by default); ``detect_ms_*`` the whole call with the flip test
and ``detect_ms_*_noflip`` without.

Run: .venv/bin/python benchmarks/bench_pose_detector.py [MODEL.onnx]
Without a model argument it uses S1's bundled detector, or else exports a randomly initialised one
(the speed does not depend on the weights). Prints JSON; the target is ≤ 15 ms at 1 thread. On a shared machine wall times include waiting for a
core: ``onnx_cpu_ms_*_t1`` (process CPU time) is then the better estimate of the idle single-core cost.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.errors import EgoAvatarError
from egoavatar.headset import ego_camera
from egoavatar.pose_detector import CropSpec, EgoPoseDetector, NetConfig, PoseNet, model_metadata
from egoavatar.training.pose_detector import export_onnx


def _model() -> tuple[Path, str]:
    if len(sys.argv) > 1:
        return Path(sys.argv[1]), "argument"
    try:
        return AvatarBundle.open("s1").path("pose_detector"), "s1 bundle"
    except EgoAvatarError:
        cam = ego_camera()
        crop = CropSpec.for_camera(cam).crop_camera(cam)
        net = PoseNet(crop, NetConfig())
        tmp = Path(tempfile.mkdtemp())
        torch.save({"model": net.state_dict(), "meta": model_metadata(crop, net.cfg, 1.0)}, tmp / "net.pt")
        return export_onnx(tmp / "net.pt", tmp / "net.onnx"), "random weights"


def _median_ms(fn, repeat: int, clock=time.perf_counter) -> float:
    for _ in range(5):
        fn()
    ts = []
    for _ in range(repeat):
        t = clock()
        fn()
        ts.append(clock() - t)
    return float(np.median(ts) * 1e3)


def main() -> None:
    path, source = _model()
    cam = ego_camera()
    img = np.random.default_rng(0).integers(0, 255, (cam.height, cam.width, 3), dtype=np.uint8)
    rows = {"model": str(path), "source": source, "bytes": path.stat().st_size, "cpu": platform.processor(),
            "cores": os.cpu_count(), "load_avg_1min": os.getloadavg()[0]}
    for threads in (1, 2):
        det = EgoPoseDetector(path, threads=threads, providers=["CPUExecutionProvider"])
        x = np.random.default_rng(1).random((1, 3, det.size, det.size), dtype=np.float32)
        rows[f"onnx_ms_{det.size}_t{threads}"] = _median_ms(lambda d=det, x=x: d.run(x), 50)
        if threads == 1:  # CPU time of the process: the single-core cost even on a loaded machine
            rows[f"onnx_cpu_ms_{det.size}_t1"] = _median_ms(lambda d=det, x=x: d.run(x), 50, time.process_time)
        rows[f"flip_ms_{det.size}_t{threads}"] = _median_ms(lambda d=det, x=x: d.infer(x), 50)
        if threads == 1:
            rows[f"flip_cpu_ms_{det.size}_t1"] = _median_ms(lambda d=det, x=x: d.infer(x), 50, time.process_time)
        rows[f"detect_ms_320x256_t{threads}"] = _median_ms(lambda d=det: d.detect(img, cam), 50)
        one = EgoPoseDetector(path, threads=threads, providers=["CPUExecutionProvider"], flip_test=False)
        rows[f"detect_ms_320x256_t{threads}_noflip"] = _median_ms(lambda d=one: d.detect(img, cam), 50)
        xb = np.repeat(x, 8, axis=0)
        rows[f"onnx_ms_per_frame_B8_t{threads}"] = _median_ms(lambda d=det, x=xb: d.run(x), 10) / 8
    json.dump({"pose_detector": rows}, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
