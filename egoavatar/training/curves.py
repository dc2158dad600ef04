"""Training curves as PNG (OpenCV; no matplotlib): one shared plotter for every training script."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

COLOURS = [(200, 90, 30), (30, 30, 220), (30, 150, 30), (150, 30, 150), (0, 140, 200), (90, 90, 90), (120, 60, 0)]


@dataclass
class Panel:
    """One plot: ``series`` are (label, values) aligned with ``xs``; NaN values are skipped."""

    name: str
    xs: Sequence[float]
    series: Sequence[tuple[str, Sequence[float]]]
    log_y: bool = False
    x_label: str = "step"


def plot_panels(path: Path, panels: Sequence[Panel], title: str = "", size: tuple[int, int] = (540, 370)) -> None:
    """Panels side by side -> ``path`` (PNG)."""
    W, H = size
    pad = 55
    canvas = np.full((H, W * max(1, len(panels)), 3), 255, np.uint8)
    for p, panel in enumerate(panels):
        ox = p * W
        xs = np.asarray(panel.xs, dtype=np.float64)
        vals = np.array([v for _, s in panel.series for v in s], dtype=np.float64)
        vals = vals[np.isfinite(vals) & ((vals > 0) if panel.log_y else True)]
        if len(vals) == 0 or len(xs) == 0:
            continue
        f = np.log10 if panel.log_y else (lambda x: np.asarray(x, dtype=np.float64))
        lo, hi = float(f(vals.min())), float(f(vals.max()))
        if hi - lo < 1e-9:
            lo, hi = lo - 0.5, hi + 0.5
        x0, x1, y0, y1 = ox + pad, ox + W - 15, H - pad, 30
        cv2.rectangle(canvas, (x0, y1), (x1, y0), (0, 0, 0), 1)
        s_lo, s_hi = float(xs.min()), max(float(xs.max()), float(xs.min()) + 1)
        for frac in (0.0, 0.5, 1.0):
            y = int(y0 + (y1 - y0) * frac)
            v = lo + (hi - lo) * frac
            cv2.putText(canvas, f"{10 ** v if panel.log_y else v:.3g}", (ox + 2, y + 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.35, (0, 0, 0), 1, cv2.LINE_AA)
        for li, (label, s) in enumerate(panel.series):
            colour = COLOURS[li % len(COLOURS)]
            pts = [(int(x0 + (x1 - x0) * (x - s_lo) / (s_hi - s_lo)), int(y0 + (y1 - y0) * (float(f(v)) - lo) / (hi - lo)))
                   for x, v in zip(xs, s, strict=False) if np.isfinite(v) and (v > 0 or not panel.log_y)]
            if len(pts) > 1:
                cv2.polylines(canvas, [np.array(pts, np.int32)], False, colour, 2, cv2.LINE_AA)
            if len(pts) < 200:
                for q in pts:
                    cv2.circle(canvas, q, 2, colour, -1)
            cv2.putText(canvas, label, (x1 - 110, y1 + 18 + 16 * li), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                        cv2.LINE_AA)
        cv2.putText(canvas, f"{panel.name} vs {panel.x_label} ({s_lo:g}..{xs.max():g})", (x0, y0 + 30),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, title, (pad, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), canvas)
