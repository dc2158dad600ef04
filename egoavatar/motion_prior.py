"""MotionPrior: a learned temporal prior over the 25 joints, between the EgoPoseDetector and the IKSolver.

A down-facing fisheye camera sees the legs small, foreshortened and often hidden by the torso; the
headset's tracking gives the head trajectory exactly. The prior takes a window of the detector's
world joints with their confidences and the headset poses, and returns the joints of one frame of
the window: the last (``causal``, for live streams: it reads no future frame and adds no latency) or
the centre (``windowed``, for whole videos: past and future frames). The IKSolver then fits θ to
the refined joints with its four energies unchanged, so the prior is a stage in front of it, and
turning it off gives exactly the IK without it. The windowed mode may filter its joints over time as
well (``temporal_smooth``, zero-phase: it reads future frames, which only that mode may).

Coordinates. A window is expressed in the canonical frame of its reference frame r: origin the
headset position of frame r on the floor (y = 0), y up, z the headset's heading (the horizontal part
of its image-down axis minus its optical axis, both of which point forwards for a down-facing
camera). The network sees, per frame, the canonical joints (zero where the confidence is zero),
the confidences, the headset's rotation (two columns) and position in that frame, and a flag for
frames padded at the start of a stream; it predicts frame r's canonical joints.

The network is trained by ``egoavatar.training.motion_prior`` on the motion library alone, with
the detectors' real errors as its corruption model, and runs here with ONNX Runtime.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d
from torch import Tensor, nn

from egoavatar.character.skeleton import KEYPOINT_MIRROR, LEG_JOINTS, NUM_KEYPOINTS
from egoavatar.errors import InvalidInputError
from egoavatar.onnx_model import load_onnx_model
from egoavatar.paths import assets_dir

MODES = ("causal", "windowed")
FEATURES = NUM_KEYPOINTS * 3 + NUM_KEYPOINTS + 6 + 3 + 1  # joints, confidences, head rotation, head position, present
META_KEY = "egoavatar.motion_prior"
FORMAT_VERSION = 1
ENV_SWITCH = "EGOAVATAR_MOTION_PRIOR"  # "off" turns the prior off everywhere (the paper's IK)
SPEED_SPAN = 3  # the adaptive filter's speed estimate: the joint's displacement over ±3 frames
EURO_D_CUTOFF = 0.04  # the causal One Euro filter's speed estimate: low-passed at 1 Hz (at 25 fps), as its authors'


def prior_path(mode: str) -> Path:
    """The committed prior of one mode (shared by every avatar: it models motion, not appearance)."""
    if mode not in MODES:
        raise InvalidInputError(f"motion prior mode must be one of {', '.join(MODES)}, got {mode!r}")
    return assets_dir() / "models" / f"motion_prior_{mode}.onnx"


def prior_enabled() -> bool:
    """False when ``EGOAVATAR_MOTION_PRIOR=off`` (or 0/false/no)."""
    return os.environ.get(ENV_SWITCH, "on").strip().lower() not in ("off", "0", "false", "no")


# ----------------------------------------------------------------------------- canonical frames (pure)
def heading_frames(head_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Headset camera-to-world poses [..., 4, 4] -> canonical rotations [..., 3, 3] and origins [..., 3].

    The rotation maps canonical to world coordinates (a yaw about y); the origin is the headset's
    position dropped to the floor."""
    R = head_c2w[..., :3, :3]
    h = R[..., :, 1] - R[..., :, 2]
    hx, hz = h[..., 0], h[..., 2]
    norm = np.sqrt(hx * hx + hz * hz)
    c = np.where(norm > 1e-9, hz / np.maximum(norm, 1e-9), 1.0)
    s = np.where(norm > 1e-9, hx / np.maximum(norm, 1e-9), 0.0)
    z, o = np.zeros_like(c), np.ones_like(c)
    Ry = np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)
    origin = head_c2w[..., :3, 3].copy()
    origin[..., 1] = 0.0
    return Ry, origin


def to_canonical(points: np.ndarray, R: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World points [B, ..., 3] -> the canonical frame (R [B, 3, 3], origin [B, 3]) of each batch row."""
    shape = (points.shape[0],) + (1,) * (points.ndim - 2) + (3,)
    p = points - origin.reshape(shape)
    return np.einsum("bji,b...j->b...i", R, p)


def from_canonical(points: np.ndarray, R: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Canonical points [B, ..., 3] -> world (the inverse of ``to_canonical``)."""
    shape = (points.shape[0],) + (1,) * (points.ndim - 2) + (3,)
    return np.einsum("bij,b...j->b...i", R, points) + origin.reshape(shape)


def window_features(
    joints: np.ndarray,  # [B, W, 25, 3] world
    conf: np.ndarray,  # [B, W, 25]
    head_c2w: np.ndarray,  # [B, W, 4, 4]
    present: np.ndarray,  # [B, W] 1 for real frames, 0 for padding
    ref: int,  # index of the reference frame in the window
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # features [B, W, F] float32, R [B, 3, 3], origin [B, 3]
    """The network's input for a batch of windows, and the reference frames' canonical transforms."""
    R, origin = heading_frames(head_c2w[:, ref])
    c = np.where(np.isfinite(joints).all(-1) & np.isfinite(conf), np.clip(conf, 0.0, 1.0), 0.0)
    jc = to_canonical(np.nan_to_num(joints), R, origin) * (c[..., None] > 0)
    head_R = np.einsum("bji,bwjk->bwik", R, head_c2w[..., :3, :3])[..., :, :2]
    head_p = to_canonical(head_c2w[..., :3, 3], R, origin)
    B, W = joints.shape[:2]
    feats = np.concatenate([jc.reshape(B, W, -1), c, head_R.reshape(B, W, 6), head_p, present[..., None]], -1)
    return feats.astype(np.float32), R, origin


def refine_clip(
    run_windows,  # (joints [B, W, 25, 3], conf [B, W, 25], head [B, W, 4, 4], present [B, W]) -> world joints [B, 25, 3]
    joints: np.ndarray, conf: np.ndarray, head_c2w: np.ndarray,  # [T, 25, 3], [T, 25], [T, 4, 4]
    window: int, ref: int, batch: int = 256,
    frames: np.ndarray | None = None,  # [N] which frames to refine (default: all T)
) -> np.ndarray:  # [N, 25, 3]
    """Every frame of a clip (or of ``frames``) as the reference of its own window; frames before the start
    (and after the end) are the first (last) frame repeated, flagged as padding."""
    T = len(joints)
    pos = np.arange(-ref, T + window - 1 - ref)
    idx = np.clip(pos, 0, T - 1)
    present = ((pos >= 0) & (pos < T)).astype(np.float32)
    frames = np.arange(T) if frames is None else np.asarray(frames, dtype=np.int64)
    out = np.empty((len(frames), NUM_KEYPOINTS, 3))
    for s in range(0, len(frames), batch):
        rows = frames[s:s + batch, None] + np.arange(window)[None]  # window rows in idx
        out[s:s + len(rows)] = run_windows(joints[idx[rows]], conf[idx[rows]], head_c2w[idx[rows]], present[rows])
    return out


def smooth_radius(sigma: float) -> int:
    """Frames on each side that ``temporal_smooth`` reads (scipy's Gaussian kernel, truncated at 4 σ)."""
    return int(4.0 * sigma + 0.5) if sigma > 0 else 0


def temporal_smooth(joints: np.ndarray, sigma: float) -> np.ndarray:  # [T, 25, 3], frames -> [T, 25, 3]
    """A zero-phase Gaussian filter over time (``sigma`` in frames, the ends extended by their frame): it
    reads past and future frames alike, so only the windowed mode may use it; 0 returns the input."""
    if sigma <= 0:
        return joints
    return gaussian_filter1d(joints, sigma, axis=0, mode="nearest")


def filter_radius(sigma: float, sigma_slow: float = 0.0) -> int:
    """Frames on each side that ``adaptive_smooth`` reads."""
    if sigma_slow <= 0 or sigma_slow == sigma:
        return smooth_radius(sigma)
    return max(smooth_radius(max(sigma, sigma_slow)), SPEED_SPAN)


def adaptive_smooth(joints: np.ndarray, sigma: float, sigma_slow: float = 0.0,
                    speed_cm: float = 1.0) -> np.ndarray:  # [T, 25, 3] -> [T, 25, 3]
    """``temporal_smooth`` whose width follows each joint's speed: ``sigma`` frames where the joint moves much
    faster than ``speed_cm`` cm a frame, ``sigma_slow`` where it rests, σ = sigma + (sigma_slow − sigma) ·
    exp(−v / speed_cm) between. Noise costs the most jitter where the motion is slow, and a wide filter costs the
    least accuracy there (the idea of the One Euro filter, zero-phase here). The speed v is the joint's over
    ±SPEED_SPAN frames; the ends are extended by their frame. ``sigma_slow`` 0 (or equal to ``sigma``): the fixed
    filter exactly."""
    if sigma_slow <= 0 or sigma_slow == sigma:
        return temporal_smooth(joints, sigma)
    T = len(joints)
    t = np.arange(T)
    fwd, back = joints[np.minimum(t + SPEED_SPAN, T - 1)], joints[np.maximum(t - SPEED_SPAN, 0)]
    v = np.linalg.norm(fwd - back, axis=-1) * (100.0 / (2 * SPEED_SPAN))  # [T, 25] cm per frame
    s = np.maximum(sigma + (sigma_slow - sigma) * np.exp(-v / max(speed_cm, 1e-6)), 1e-3)
    R = filter_radius(sigma, sigma_slow)
    k = np.arange(-R, R + 1)
    w = np.exp(-0.5 * (k / s[..., None]) ** 2)  # [T, 25, K]
    w /= w.sum(-1, keepdims=True)
    x = joints[np.clip(t[:, None] + k, 0, T - 1)]  # [T, K, 25, 3]
    return np.einsum("tjk,tkjc->tjc", w, x)


def _euro_alpha(cutoff: np.ndarray | float) -> np.ndarray:
    """A first-order low-pass's smoothing factor at ``cutoff`` cycles a frame (a sample period of one frame)."""
    return 1.0 / (1.0 + 1.0 / (2.0 * np.pi * np.asarray(cutoff, dtype=np.float64)))


def one_euro(joints: np.ndarray, min_cutoff: float, beta: float, state: EuroState | None = None,
             d_cutoff: float = EURO_D_CUTOFF) -> tuple[np.ndarray, EuroState]:  # [T, 25, 3] -> [T, 25, 3]
    """The One Euro filter (Casiez et al. 2012), causal, per joint: a first-order low-pass whose cutoff (cycles a
    frame) rises from ``min_cutoff`` with the joint's filtered speed v (cm a frame) as min_cutoff + beta · v, so a
    resting joint is smoothed much and a moving one lags little. It reads no future frame; ``state`` carries it
    from one call to the next (streaming one frame at a time gives the whole clip's output exactly)."""
    out = np.empty_like(joints)
    prev, dprev = (None, None) if state is None else (state.value, state.speed)
    a_d = _euro_alpha(d_cutoff)
    for t, x in enumerate(joints):
        if prev is None:
            prev, dprev = x.copy(), np.zeros_like(x)
        else:
            dprev = a_d * (x - prev) + (1.0 - a_d) * dprev
            a = _euro_alpha(min_cutoff + beta * 100.0 * np.linalg.norm(dprev, axis=-1, keepdims=True))
            prev = a * x + (1.0 - a) * prev
        out[t] = prev
    return out, EuroState(prev.copy(), dprev.copy())


@dataclass
class EuroState:
    """``one_euro`` between calls: the last filtered joints [25, 3] and their filtered change a frame [25, 3]."""

    value: np.ndarray
    speed: np.ndarray


def mirror_camera_frame(points: np.ndarray) -> np.ndarray:
    """Points in the headset camera frame [..., 25, 3] of the mirrored person (x negated, left/right swapped)."""
    out = points[..., list(KEYPOINT_MIRROR), :].copy()
    out[..., 0] *= -1
    return out


# ----------------------------------------------------------------------------- the network
class MotionPriorNet(nn.Module):
    """A window of per-frame features [B, W, F] -> the reference frame's canonical joints [B, 25, 3].

    ``tcn``: dilated temporal convolutions with residual blocks, read out at the reference frame
    (``causal_conv``: each frame's features see only itself and earlier frames, so every frame's read-out
    is a causal estimate and training can supervise all of them); ``mlp``: the flattened window through
    fully connected layers. The output is a correction of the reference frame's input joints (zero where
    they are missing), so an identity is easy to learn."""

    def __init__(self, window: int, ref: int, kind: str = "tcn", width: int = 192, depth: int = 4,
                 causal_conv: bool = False):
        super().__init__()
        if kind not in ("tcn", "mlp"):
            raise InvalidInputError(f"motion prior kind must be tcn or mlp, got {kind!r}")
        self.window, self.ref, self.kind, self.causal_conv = window, ref, kind, causal_conv
        if kind == "tcn":
            self.inp = nn.Conv1d(FEATURES, width, 1)
            self.blocks = nn.ModuleList(
                nn.Sequential(nn.Conv1d(width, width, 3, padding=0 if causal_conv else 2 ** i, dilation=2 ** i),
                              nn.GELU(), nn.Conv1d(width, width, 1)) for i in range(depth))
            self.out = nn.Sequential(nn.Linear(width + FEATURES, width), nn.GELU(), nn.Linear(width, NUM_KEYPOINTS * 3))
        else:
            self.mlp = nn.Sequential(nn.Linear(window * FEATURES, width * 4), nn.GELU(), nn.Linear(width * 4, width * 4),
                                     nn.GELU(), nn.Linear(width * 4, NUM_KEYPOINTS * 3))

    def _frames(self, x: Tensor) -> Tensor:  # [B, W, F] -> per-frame features [B, width, W]
        h = self.inp(x.transpose(1, 2))
        for i, blk in enumerate(self.blocks):
            h = h + blk(nn.functional.pad(h, (2 * 2 ** i, 0)) if self.causal_conv else h)
        return h

    def forward(self, x: Tensor) -> Tensor:  # [B, W, F] -> [B, 25, 3]
        B = x.shape[0]
        base = x[:, self.ref, : NUM_KEYPOINTS * 3].reshape(B, NUM_KEYPOINTS, 3)
        if self.kind == "tcn":
            y = self.out(torch.cat([self._frames(x)[:, :, self.ref], x[:, self.ref]], -1))
        else:
            y = self.mlp(x.reshape(B, -1))
        return base + y.reshape(B, NUM_KEYPOINTS, 3)

    def forward_all(self, x: Tensor) -> Tensor:  # [B, W, F] -> every frame's read-out [B, W, 25, 3] (tcn only)
        """The read-out at every frame of the window (training's dense term; ``forward`` is frame ``ref``'s)."""
        B, W = x.shape[:2]
        y = self.out(torch.cat([self._frames(x).transpose(1, 2), x], -1))
        return (x[..., : NUM_KEYPOINTS * 3] + y).reshape(B, W, NUM_KEYPOINTS, 3)


# ----------------------------------------------------------------------------- runtime (ONNX)
class MotionPrior:
    """An exported MotionPrior (ONNX) of one mode: windows in, the reference frames' world joints out."""

    def __init__(self, path: str | Path, threads: int = 1):
        self.session, self.meta = load_onnx_model(path, "motion prior", META_KEY, FORMAT_VERSION, threads,
                                                  ["CPUExecutionProvider"])
        self.mode, self.window, self.ref = self.meta["mode"], int(self.meta["window"]), int(self.meta["ref"])
        # how much of the prior's joint the IK gets where the detector saw the joint (``blend_legs`` for the
        # knees, ankles and toes; the same as ``blend`` in files that predate it), and (windowed) the temporal
        # filter's width in frames over the blended joints; all chosen on validation
        self.blend = float(self.meta.get("blend", 1.0))
        self.blend_legs = float(self.meta.get("blend_legs", self.blend))
        self.smooth = float(self.meta.get("smooth", 0.0))
        # windowed: the filter's width where a joint rests and the speed (cm a frame) of the change between the
        # two (``adaptive_smooth``); files without them filter with ``smooth`` alone
        self.smooth_slow = float(self.meta.get("smooth_slow", 0.0))
        self.smooth_speed = float(self.meta.get("smooth_speed", 1.0))
        # causal: the One Euro filter over the blended joints (``one_euro``; min cutoff 0: none)
        self.euro_cutoff = float(self.meta.get("euro_cutoff", 0.0))
        self.euro_beta = float(self.meta.get("euro_beta", 0.0))
        self.path = Path(path)

    @classmethod
    def load(cls, mode: str = "causal", threads: int = 1) -> MotionPrior:
        """The committed prior of ``mode`` (assets/models/motion_prior_{mode}.onnx)."""
        return cls(prior_path(mode), threads)

    def run_windows(self, joints: np.ndarray, conf: np.ndarray, head_c2w: np.ndarray,
                    present: np.ndarray) -> np.ndarray:
        """Batches of windows ([B, W, 25, 3], [B, W, 25], [B, W, 4, 4], [B, W]) -> world joints [B, 25, 3]."""
        feats, R, origin = window_features(joints, conf, head_c2w, present, self.ref)
        (out,) = self.session.run(None, {"window": feats})
        return from_canonical(out.astype(np.float64), R, origin)

    @property
    def weights(self) -> np.ndarray:
        """The model's blend per joint [25]: ``blend_legs`` on the legs' joints, ``blend`` elsewhere."""
        return joint_blend(self.blend, self.blend_legs)

    def filter(self, blended: np.ndarray, smooth: float | None = None, smooth_slow: float | None = None,
               smooth_speed: float | None = None) -> np.ndarray:  # [T, 25, 3] -> [T, 25, 3]
        """The windowed mode's temporal filter over blended joints (the model's settings unless given)."""
        return adaptive_smooth(blended, self.smooth if smooth is None else smooth,
                               self.smooth_slow if smooth_slow is None else smooth_slow,
                               self.smooth_speed if smooth_speed is None else smooth_speed)

    @property
    def filter_radius(self) -> int:
        """Frames on each side of a frame that its temporal filter reads."""
        return filter_radius(self.smooth, self.smooth_slow)

    def refine(self, joints: np.ndarray, conf: np.ndarray, head_c2w: np.ndarray, batch: int = 256,
               blend: float | None = None, smooth: float | None = None,
               blend_legs: float | None = None, smooth_slow: float | None = None,
               smooth_speed: float | None = None, euro: tuple[float, float] | None = None) -> np.ndarray:
        """A whole clip ([T, 25, 3] world, [T, 25], [T, 4, 4]) -> refined world joints [T, 25, 3].

        Each frame is the reference of its own window; frames before the start (and, windowed, after
        the end) are the first (last) frame repeated, flagged as padding. Detected joints are the
        ``blend`` mix of the prior's and the detector's (``blend_legs`` on the legs: default ``blend`` when
        that is given, else the model's), missing ones the prior's; windowed, the mix is then filtered over
        time with ``smooth`` (frames; ``smooth_slow`` / ``smooth_speed``: ``adaptive_smooth``; default: the
        model's); causal, with the One Euro filter (``euro``: min cutoff and beta; default: the model's)."""
        joints, conf, head_c2w = _check_clip(joints, conf, head_c2w)
        smooth = self.smooth if smooth is None else smooth
        smooth_slow = self.smooth_slow if smooth_slow is None else smooth_slow
        if (smooth > 0 or smooth_slow > 0) and self.mode != "windowed":
            raise InvalidInputError("only the windowed motion prior smooths over time (it reads future frames)")
        if blend_legs is None:
            blend_legs = self.blend_legs if blend is None else blend
        w = joint_blend(self.blend if blend is None else blend, blend_legs)
        blended = blend_refined(self.network(joints, conf, head_c2w, batch), joints, conf, w)
        if self.mode == "causal":
            return self.causal_filter(blended, None, euro)[0]
        return self.filter(blended, smooth, smooth_slow, smooth_speed)

    def network(self, joints: np.ndarray, conf: np.ndarray, head_c2w: np.ndarray,
                batch: int = 256) -> np.ndarray:  # [T, 25, 3], [T, 25], [T, 4, 4] -> [T, 25, 3]
        """The network's own joints for a clip (each frame the reference of its window), before any blend or
        filter: what its validation figure scores."""
        joints, conf, head_c2w = _check_clip(joints, conf, head_c2w)
        return refine_clip(self.run_windows, joints, conf, head_c2w, self.window, self.ref, batch)

    def causal_filter(self, blended: np.ndarray, state: EuroState | None = None,
                      euro: tuple[float, float] | None = None) -> tuple[np.ndarray, EuroState | None]:
        """The causal mode's filter over blended joints [T, 25, 3] (the model's One Euro settings unless given;
        none: the input and no state)."""
        cutoff, beta = (self.euro_cutoff, self.euro_beta) if euro is None else euro
        if cutoff <= 0:
            return blended, None
        return one_euro(blended, cutoff, beta, state)

    @property
    def reach(self) -> tuple[int, int]:
        """(past, future): how many frames before and after a frame its refined joints depend on (the window
        around the reference and, windowed, the temporal filter's radius)."""
        r = self.filter_radius
        return self.ref + r, self.window - 1 - self.ref + r

    def step(self, state: PriorState, joints: np.ndarray, conf: np.ndarray,
             head_c2w: np.ndarray) -> tuple[np.ndarray, PriorState]:
        """Causal streaming: one frame ([25, 3], [25], [4, 4]) -> its refined joints [25, 3] and the new state.

        The state holds the last ``window`` frames as plain arrays, so any replica can continue it."""
        if self.mode != "causal":
            raise InvalidInputError("only the causal motion prior runs frame by frame")
        j, c, h = _check_clip(np.asarray(joints)[None], np.asarray(conf)[None], np.asarray(head_c2w)[None])
        W = self.window
        if state.joints is None:
            state = PriorState(np.repeat(j, W, 0), np.repeat(c, W, 0), np.repeat(h, W, 0), np.zeros(W, np.float32))
        window = (np.concatenate([state.joints[1:], j]), np.concatenate([state.conf[1:], c]),
                  np.concatenate([state.head[1:], h]), np.concatenate([state.present[1:], [1.0]]).astype(np.float32))
        out = self.run_windows(window[0][None], window[1][None], window[2][None], window[3][None])
        out, euro = self.causal_filter(blend_refined(out, j, c, self.weights), state.euro)
        return out[0], PriorState(*window, euro=euro)


@dataclass
class PriorState:
    """A causal prior's window between frames: the last W frames' world joints, confidences, headset poses."""

    joints: np.ndarray | None = None  # [W, 25, 3]
    conf: np.ndarray | None = None  # [W, 25]
    head: np.ndarray | None = None  # [W, 4, 4]
    present: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # [W]
    euro: EuroState | None = None  # the One Euro filter's, when the prior has one


def joint_blend(blend: float, blend_legs: float) -> np.ndarray:  # -> [25]
    """Per-joint weights of the prior against the detector: ``blend_legs`` on LEG_JOINTS, ``blend`` elsewhere."""
    w = np.full(NUM_KEYPOINTS, float(blend))
    w[list(LEG_JOINTS)] = float(blend_legs)
    return w


def blend_refined(refined: np.ndarray, joints: np.ndarray, conf: np.ndarray, w: float | np.ndarray) -> np.ndarray:
    """[T, 25, 3]: w · prior + (1 − w) · detector where the detector has the joint, the prior elsewhere; ``w``
    one weight or one per joint [25]."""
    w = np.asarray(w, dtype=np.float64)
    if (w >= 1.0).all():
        return refined
    w = w[:, None] if w.ndim == 1 else w
    seen = (np.nan_to_num(conf) > 0) & np.isfinite(joints).all(-1)
    return np.where(seen[..., None], w * refined + (1.0 - w) * np.nan_to_num(joints), refined)


def _check_clip(joints, conf, head_c2w) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    joints = np.asarray(joints, dtype=np.float64)
    conf = np.asarray(conf, dtype=np.float64)
    head_c2w = np.asarray(head_c2w, dtype=np.float64)
    T = len(joints)
    if joints.shape != (T, NUM_KEYPOINTS, 3) or conf.shape != (T, NUM_KEYPOINTS) or head_c2w.shape != (T, 4, 4):
        raise InvalidInputError(f"motion prior needs joints [T, 25, 3], confidences [T, 25] and headset poses "
                                f"[T, 4, 4]; got {joints.shape}, {conf.shape}, {head_c2w.shape}")
    if T == 0:
        raise InvalidInputError("motion prior needs at least one frame")
    if not np.isfinite(head_c2w).all():
        raise InvalidInputError("headset poses must be finite")
    return joints, conf, head_c2w


def refined_confidence(conf: np.ndarray, min_valid: int = 4) -> np.ndarray:
    """Confidences [..., 25] of refined joints for the IK: 1 where the frame had ``min_valid`` detected joints,
    the detector's own where it had fewer (the IK then holds its last pose, as without the prior)."""
    conf = np.nan_to_num(np.asarray(conf, dtype=np.float64))
    enough = (conf > 0).sum(-1, keepdims=True) >= min_valid
    return np.where(enough, 1.0, conf)
