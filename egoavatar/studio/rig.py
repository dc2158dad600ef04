"""The studio's cameras: a dome of pinhole cameras around the capture volume (the headset's fisheye is
``egoavatar.headset``)."""

from __future__ import annotations

import numpy as np

from egoavatar.cameras import Camera, look_at, pinhole_K

DOME_RADIUS_M = 4.0
DOME_CENTRE = np.array([0.0, 1.0, 0.0])
DOME_FOV_DEG = 46.0
NUM_TRAIN_VIEWS, NUM_HOLDOUT_VIEWS = 32, 5


def dome_cameras(size: int, num_train: int = NUM_TRAIN_VIEWS, num_holdout: int = NUM_HOLDOUT_VIEWS) -> list[Camera]:
    """Pinhole cameras uniformly on the walls and ceiling; the hold-out views are interleaved."""
    n = num_train + num_holdout
    golden = np.pi * (3.0 - np.sqrt(5.0))
    lo, hi = np.sin(np.deg2rad(-5.0)), np.sin(np.deg2rad(72.0))
    cams = []
    f = 0.5 * size / np.tan(np.deg2rad(DOME_FOV_DEG) / 2)
    K = pinhole_K(f, size, size)
    holdout = set(np.round(np.linspace(0, n - 1, num_holdout + 2)[1:-1]).astype(int).tolist()) if num_holdout else set()
    while len(holdout) < num_holdout:
        holdout.add(max(set(range(n)) - holdout))
    ti = hi_ = 0
    for i in range(n):
        s = lo + (hi - lo) * (i + 0.5) / n
        r = np.sqrt(1 - s * s)
        eye = DOME_CENTRE + DOME_RADIUS_M * np.array([r * np.cos(golden * i), s, r * np.sin(golden * i)])
        eye[1] = max(eye[1], 0.25)
        if i in holdout:
            name, hi_ = f"holdout{hi_}", hi_ + 1
        else:
            name, ti = f"cam{ti:02d}", ti + 1
        cams.append(Camera(name, "pinhole", size, size, K, look_at(eye, DOME_CENTRE)))
    return cams
