"""Training the MotionPrior on the motion library, with the detectors' real errors as its corruption model.

Data. Every clip of ``prior_training_clips()`` (the library without any protocol's test clips and
without the prior's validation clips) retargeted to the three subjects' characters at three speeds,
and mirrored: world joints and headset poses at 25 fps, no rendering. Corruption. The EgoPoseDetectors
(personalised and generic) run over studio captures of the ``prior_pairs`` clips; their per-frame
errors, in the headset camera's frame, and confidences are a pool of real error sequences. A training
window takes a random snippet of it (mirrored, scaled), Gaussian noise, dropped joints and occluded
legs, on top of a random library window. Validation: the detectors' real output on captures of the
``prior_val`` clips, which nothing trains on.

Training accumulates: ``train`` resumes from the run directory's checkpoint, or else starts from the
committed ONNX prior's weights (its fp32 initialisers are the network's parameters, its metadata the runs
and curves so far), and appends each run to the history that the ONNX metadata and the curves carry.
Every run first scores its starting weights on its own validation captures, so a run that only changes
the validation data (a retrained detector) is still adopted only when it improves on the same figure.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import onnx
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.character.skeleton import KEYPOINT_GROUPS, KEYPOINT_MIRROR, KEYPOINT_NAMES, NUM_KEYPOINTS
from egoavatar.dataset import StudioDataset
from egoavatar.errors import InvalidInputError, NotFoundError
from egoavatar.evaluation.detections import cached_detections
from egoavatar.headset import head_poses
from egoavatar.motion_prior import (
    FEATURES,
    FORMAT_VERSION,
    META_KEY,
    MODES,
    MotionPriorNet,
    from_canonical,
    mirror_camera_frame,
    prior_path,
    refine_clip,
    window_features,
)
from egoavatar.pose_detector import generic_model_path
from egoavatar.studio.mocap import load_clip, prior_training_clips
from egoavatar.studio.retarget import retarget
from egoavatar.training.curves import Panel, plot_panels
from egoavatar.training.schedule import warmup_cosine

Log = Callable[[str], None]
SUBJECTS = ("s1", "s2", "s3")
SPEEDS = (0.8, 1.0, 1.25)
LEGS = [i for i, n in enumerate(KEYPOINT_NAMES) if any(k in n for k in ("hip", "knee", "ankle", "toe"))]
LEFT_LEG = [i for i in LEGS if KEYPOINT_NAMES[i].startswith("left")]
RIGHT_LEG = [i for i in LEGS if KEYPOINT_NAMES[i].startswith("right")]
GROUPS = {"knees": KEYPOINT_GROUPS["knees"], "ankles_toes": KEYPOINT_GROUPS["ankles/toes"]}


def windows_of(mode: str, window: int) -> int:
    """The reference frame of a window: its last frame (causal) or its centre (windowed)."""
    if mode not in MODES:
        raise InvalidInputError(f"mode must be one of {', '.join(MODES)}")
    return window - 1 if mode == "causal" else window // 2


# ----------------------------------------------------------------------------- data
@dataclass
class Sequences:
    """Concatenated sequences: joints [N, 25, 3] world, headset poses [N, 4, 4], and each frame's sequence id."""

    joints: np.ndarray
    head: np.ndarray
    seq: np.ndarray  # [N] int

    def starts(self, window: int) -> np.ndarray:
        """Every frame index i such that i .. i + window − 1 lies in one sequence."""
        ok = np.zeros(len(self.seq), bool)
        if len(self.seq) >= window:
            ok[: len(self.seq) - window + 1] = self.seq[: len(self.seq) - window + 1] == self.seq[window - 1:]
        return np.flatnonzero(ok)


def library_motion(cache: Path, log: Log = print) -> Sequences:
    """The prior's training motion (cached as an .npz: ~1 min per subject to retarget)."""
    clips = prior_training_clips()
    if cache.is_file():
        d = np.load(cache)
        if list(d["clips"]) == clips:
            return Sequences(d["joints"], d["head"], d["seq"])
    joints, head, seq = [], [], []
    for s in SUBJECTS:
        char = AvatarBundle.open(s).character()
        t0 = time.perf_counter()
        for c in clips:
            bvh = load_clip(c)
            for speed in SPEEDS:
                th = retarget(bvh, char, fps=25.0 / speed)
                if th.shape[0] < 8 or not torch.isfinite(th).all():
                    continue
                th[:, [0, 2]] -= th[:, [0, 2]].mean(0, keepdim=True)
                with torch.no_grad():
                    kp = char.keypoints(th).double().numpy()
                joints.append(kp)
                head.append(head_poses(char, th))
                seq.append(np.full(len(kp), len(seq)))
        log(f"retargeted {len(clips)} clips × {len(SPEEDS)} speeds to {s} in {time.perf_counter() - t0:.0f} s")
    out = Sequences(np.concatenate(joints).astype(np.float32), np.concatenate(head).astype(np.float32),
                    np.concatenate(seq))
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, joints=out.joints, head=out.head, seq=out.seq, clips=np.array(clips))
    return out


def detections(model: Path, dataset: Path, log: Log = print) -> dict[str, np.ndarray]:
    """A detector's output over a studio capture (cached beside it): joints_world, confidence, plus the truth."""
    dataset = Path(dataset)
    out = dataset / f"prior_detections_{model.parent.name}_{model.stem}.npz"
    m = StudioDataset(dataset).motion()
    truth = {"gt": m["joints_world"].astype(np.float64), "head": m["head_pose"].astype(np.float64),
             "personalised": Path(model).resolve() != generic_model_path().resolve()}
    before = out.stat().st_mtime_ns if out.is_file() else None
    with np.load(cached_detections(Path(model), dataset, out)) as d:
        joints, conf = d["joints_world"], d["confidence"]
    if out.stat().st_mtime_ns != before:
        log(f"ran {model} over {dataset} ({len(joints)} frames)")
    return {"joints": joints, "conf": conf, **truth}


def detector_models(subject: str) -> list[Path]:
    """The detectors whose errors the prior learns: the subject's personalised one and the generic one."""
    return [AvatarBundle.open(subject).path("pose_detector"), generic_model_path()]


@dataclass
class ErrorPool:
    """Real detector error sequences in the headset camera frame [N, 25, 3], confidences [N, 25], sequence ids."""

    err: np.ndarray
    conf: np.ndarray
    seq: np.ndarray

    @classmethod
    def from_pairs(cls, runs: list[dict[str, np.ndarray]]) -> ErrorPool:
        err, conf, seq = [], [], []
        for i, r in enumerate(runs):
            R = r["head"][:, :3, :3]
            e = np.einsum("tji,tkj->tki", R, r["joints"] - r["gt"])  # world error -> headset camera frame
            err.append(e)
            conf.append(r["conf"])
            seq.append(np.full(len(e), i))
        return cls(np.concatenate(err).astype(np.float32), np.concatenate(conf).astype(np.float32), np.concatenate(seq))


@dataclass
class Corruption:
    """How a clean window is made to look like the detector's output."""

    p_real: float = 0.6  # a snippet of the real error pool (else noise only: the prior must keep good input)
    real_scale: tuple[float, float] = (0.5, 1.5)
    noise_m: tuple[float, float] = (0.0, 0.03)
    p_drop: tuple[float, float] = (0.0, 0.15)
    p_leg_occlusion: float = 0.3  # one leg missing for a span of the window
    p_leg_swap: float = 0.1  # the legs' detections swapped for a span


def corrupt(clean: np.ndarray, head: np.ndarray, pool: ErrorPool, cfg: Corruption,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Clean world joints [B, W, 25, 3] with their headset poses [B, W, 4, 4] -> (noisy joints, confidences)."""
    B, W = clean.shape[:2]
    R = head[..., :3, :3].astype(np.float64)
    err_cam = np.zeros((B, W, NUM_KEYPOINTS, 3))
    conf = np.ones((B, W, NUM_KEYPOINTS))
    starts = np.flatnonzero(np.r_[pool.seq[: len(pool.seq) - W + 1] == pool.seq[W - 1:], np.zeros(W - 1, bool)])
    use_real = rng.random(B) < cfg.p_real
    for b in np.flatnonzero(use_real):
        s = starts[rng.integers(len(starts))]
        e, c = pool.err[s:s + W].astype(np.float64), pool.conf[s:s + W].astype(np.float64)
        if rng.random() < 0.5:
            e, c = mirror_camera_frame(e), c[:, list(KEYPOINT_MIRROR)]
        err_cam[b] = e * rng.uniform(*cfg.real_scale)
        conf[b] = c
    noise = rng.uniform(*cfg.noise_m, size=(B, 1, 1, 1)) * rng.standard_normal((B, W, NUM_KEYPOINTS, 3))
    noisy = clean + np.einsum("bwij,bwkj->bwki", R, err_cam) + noise
    conf = np.where(use_real[:, None, None], conf, rng.uniform(0.5, 1.0, size=(B, W, NUM_KEYPOINTS)))
    drop = rng.random((B, W, NUM_KEYPOINTS)) < rng.uniform(*cfg.p_drop, size=(B, 1, 1))
    for b in np.flatnonzero(rng.random(B) < cfg.p_leg_occlusion):
        a = rng.integers(W)
        span = slice(a, min(W, a + rng.integers(3, W)))
        leg = LEFT_LEG if rng.random() < 0.5 else RIGHT_LEG
        drop[b, span, leg[1:]] = True  # the hip stays: it is near the torso, which the camera sees
    for b in np.flatnonzero(rng.random(B) < cfg.p_leg_swap):
        a = rng.integers(W)
        span = slice(a, min(W, a + rng.integers(2, 12)))
        noisy[b, span, LEFT_LEG + RIGHT_LEG] = noisy[b, span, RIGHT_LEG + LEFT_LEG]
    conf = np.where(drop, 0.0, conf)
    noisy = np.where(drop[..., None], np.nan, noisy)
    return noisy, conf


def mirror_world(joints: np.ndarray, head: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A mirrored performance (x negated, left/right swapped): joints [..., 25, 3], headset poses [..., 4, 4]."""
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    j = joints[..., list(KEYPOINT_MIRROR), :].copy()
    j[..., 0] *= -1
    return j, M @ head @ M


def sample_batch(seqs: Sequences, starts: np.ndarray, pool: ErrorPool, cfg: Corruption, window: int, ref: int,
                 batch: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> features [B, W, F] float32, every frame's target canonical joints [B, W, 25, 3] float32 (frame
    ``ref``'s is the prior's output; the others are the dense term's), present [B, W] (padding excluded)."""
    s = starts[rng.integers(len(starts), size=batch)]
    rows = s[:, None] + np.arange(window)[None]
    clean, head = seqs.joints[rows].astype(np.float64), seqs.head[rows].astype(np.float64)
    flip = rng.random(batch) < 0.5
    mj, mh = mirror_world(clean[flip], head[flip])
    clean[flip], head[flip] = mj, mh
    scale = rng.uniform(0.92, 1.08, size=(batch, 1, 1, 1))
    clean = clean * scale
    head[..., :3, 3] *= scale[..., 0]
    noisy, conf = corrupt(clean, head, pool, cfg, rng)
    present = np.ones((batch, window), np.float32)
    for b in np.flatnonzero(rng.random(batch) < 0.1):  # the start of a stream: earlier frames repeated, flagged
        k = rng.integers(1, ref + 1) if ref > 0 else 0
        noisy[b, :k], conf[b, :k], head[b, :k] = noisy[b, k], conf[b, k], head[b, k]
        present[b, :k] = 0.0
    if ref < window - 1:  # windowed: the end of a video, later frames repeated, flagged
        for b in np.flatnonzero(rng.random(batch) < 0.1):
            k = rng.integers(ref + 1, window)
            noisy[b, k:], conf[b, k:], head[b, k:] = noisy[b, k - 1], conf[b, k - 1], head[b, k - 1]
            present[b, k:] = 0.0
    feats, R, origin = window_features(noisy, conf, head, present, ref)
    target = np.einsum("bji,bwkj->bwki", R, clean - origin[:, None, None])
    return feats, target.astype(np.float32), present


# ----------------------------------------------------------------------------- validation
def refine_and_score(prior, runs: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """MPJPE (cm) of the detections and of the prior's refinement on real detector runs, overall, per leg group
    and on the personalised detectors' runs alone. ``val_cm`` is the figure that selects and adopts a prior:
    the personalised detectors' (what the pipeline runs), or all runs' when none is personalised."""
    errs_in, errs_out, personal = [], [], []
    for r in runs:
        out = prior(r["joints"], r["conf"], r["head"])
        errs_in.append(np.linalg.norm(np.nan_to_num(r["joints"]) - r["gt"], axis=-1))
        errs_out.append(np.linalg.norm(out - r["gt"], axis=-1))
        personal.append(np.full(len(out), bool(r.get("personalised", False))))
    e_in, e_out, own = np.concatenate(errs_in) * 100, np.concatenate(errs_out) * 100, np.concatenate(personal)
    res = {"mpjpe_cm_detector": float(e_in.mean()), "mpjpe_cm": float(e_out.mean())}
    for g, idx in GROUPS.items():
        res[f"{g}_cm_detector"], res[f"{g}_cm"] = float(e_in[:, idx].mean()), float(e_out[:, idx].mean())
    if own.any():
        res["personalised_cm_detector"], res["personalised_cm"] = float(e_in[own].mean()), float(e_out[own].mean())
    res["val_cm"] = res.get("personalised_cm", res["mpjpe_cm"])
    return res


def torch_refiner(net: MotionPriorNet) -> Callable:
    """A clip refiner with the torch network (what the exported ONNX file computes)."""

    def run_windows(joints, conf, head, present):
        f, R, o = window_features(joints, conf, head, present, net.ref)
        with torch.no_grad():
            return from_canonical(net(torch.from_numpy(f)).double().numpy(), R, o)

    return lambda joints, conf, head: refine_clip(run_windows, joints, conf, head, net.window, net.ref, batch=512)


# ----------------------------------------------------------------------------- training
@dataclass
class PriorConfig:
    mode: str = "causal"
    kind: str = "tcn"
    window: int = 32
    width: int = 192
    depth: int = 4
    batch: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    minutes: float = 20.0
    val_every: int = 250
    seed: int = 0
    causal_conv: bool = False  # tcn: each frame's features see no later frame (needed for a causal dense term)
    dense: float = 0.0  # weight of the term over every frame's read-out (tcn), against frame ref's
    steps: int | None = None  # stop after this many steps in this run (else after ``minutes``)
    p_real: float = Corruption.p_real  # the corruption model's share of real detector errors (else noise only)
    noise_max_m: float = Corruption.noise_m[1]  # its Gaussian noise's largest σ per window
    # this run's schedule (each run restarts AdamW): linear warm-up over its first steps, then cosine decay to
    # lr × min_lr_fraction over the run's steps or minutes, whichever runs out first (1 = a constant rate)
    warmup_steps: int = 0
    min_lr_fraction: float = 1.0

    def corruption(self) -> Corruption:
        return Corruption(p_real=self.p_real, noise_m=(0.0, self.noise_max_m))

    @property
    def ref(self) -> int:
        return windows_of(self.mode, self.window)


def build_net(cfg: PriorConfig) -> MotionPriorNet:
    torch.manual_seed(cfg.seed)
    if cfg.dense > 0 and (cfg.kind != "tcn" or (cfg.mode == "causal" and not cfg.causal_conv)):
        raise InvalidInputError("the dense term needs a tcn, with causal convolutions for a causal prior "
                                "(else the earlier frames' read-outs would see later frames)")
    return MotionPriorNet(cfg.window, cfg.ref, cfg.kind, cfg.width, cfg.depth, cfg.causal_conv)


def committed_start(path: Path, cfg: PriorConfig) -> tuple[dict[str, torch.Tensor], dict]:
    """An exported prior -> (the network's state dict, its metadata): where a new run directory starts.

    The ONNX initialisers carry the parameters under their state-dict names, in fp32, so this is exact."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    meta = json.loads(next(p.value for p in model.metadata_props if p.key == META_KEY))
    weights = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in model.graph.initializer}
    expect = build_net(cfg).state_dict()
    shapes_ok = set(weights) >= set(expect) and all(weights[k].shape == v.shape for k, v in expect.items())
    if (meta.get("mode"), meta.get("kind"), int(meta.get("window", -1)), bool(meta.get("causal_conv", False))) \
            != (cfg.mode, cfg.kind, cfg.window, cfg.causal_conv) or not shapes_ok:
        raise InvalidInputError(f"{path} is a {meta.get('mode')} {meta.get('kind')} prior of window {meta.get('window')} "
                                f"with other shapes; pass its architecture or --no-init to start from scratch")
    return {k: weights[k] for k in expect}, meta


def train(cfg: PriorConfig, out_dir: Path, seqs: Sequences, pool: ErrorPool, val_runs: list[dict[str, np.ndarray]],
          command: str = "", log: Log = print, resume: bool = True, init: Path | None = None,
          val_sets: list[str] | None = None) -> dict:
    """Train (or continue) the prior in ``out_dir`` for ``cfg.minutes``; keeps the checkpoint whose validation
    MPJPE is best (``best.pt``) beside the last one (``checkpoint.pt``); returns the run record.

    Without a checkpoint in ``out_dir``, ``init`` (an exported prior) gives the starting weights, step, runs
    and history. Each run validates its starting weights first: ``best.pt`` is written only for a step that
    beats them on this run's validation, so the adoption rule compares like with like."""
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt = out_dir / "checkpoint.pt"
    net = build_net(cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    state = {"step": 0, "history": [], "runs": [], "best_val": math.inf, "rng": None}
    if resume and ckpt.is_file():
        saved = torch.load(ckpt, weights_only=False)
        arch = ("mode", "kind", "window", "width", "depth", "causal_conv")
        if any(saved["config"].get(k, False) != getattr(cfg, k) for k in arch):
            have = ", ".join(f"{k}={saved['config'].get(k, False)}" for k in arch)
            raise InvalidInputError(f"{ckpt} is a {have} prior; pass the same architecture or another --run")
        net.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optim"])
        for g in opt.param_groups:  # a continued run may lower the rate
            g["lr"] = cfg.lr
        state = saved["state"]
        log(f"resumed from {ckpt} at step {state['step']} (best validation {state['best_val']:.3f} cm)")
    elif init is not None and Path(init).is_file():
        try:
            weights, meta = committed_start(Path(init), cfg)
        except InvalidInputError as e:  # another architecture was asked for: it starts from random weights
            log(f"not starting from the committed prior: {e}")
        else:
            net.load_state_dict(weights)
            state.update(step=int(meta.get("step", 0)), runs=list(meta.get("runs", [])),
                         history=list(meta.get("history", [])))
            log(f"starting from {init} at step {state['step']} ({len(state['runs'])} earlier runs)")
    rng = np.random.default_rng(cfg.seed + state["step"])
    if state.get("rng") is not None:
        rng.bit_generator.state = state["rng"]
    starts = seqs.starts(cfg.window)
    step0, t0 = state["step"], time.perf_counter()
    deadline = t0 + 60.0 * cfg.minutes
    losses: list[float] = []
    refine = torch_refiner(net)
    corruption = cfg.corruption()

    def validate(run_start: bool = False) -> float:
        net.eval()
        res = refine_and_score(refine, val_runs)
        net.train()
        state["history"].append({"step": state["step"], "train_loss_cm": float(np.mean(losses) * 100) if losses else None,
                                 **{k: round(v, 4) for k, v in res.items()}, **({"run_start": True} if run_start else {})})
        log(f"step {state['step']}: train {state['history'][-1]['train_loss_cm']} cm, val {res['val_cm']:.3f} cm "
            f"(all detectors {res['mpjpe_cm']:.3f}, their input {res['mpjpe_cm_detector']:.3f}; knees "
            f"{res['knees_cm']:.2f}, ankles/toes {res['ankles_toes_cm']:.2f})")
        losses.clear()
        return res["val_cm"]

    # The starting weights on this run's validation: what the run must beat. With other validation
    # captures than the checkpoint's, its best figure (and best.pt) no longer compare: start again from here.
    val_sets = [str(v) for v in val_sets] if val_sets is not None else state.get("val_sets", [])
    start_val = validate(run_start=True)
    if val_sets != state.get("val_sets", val_sets):
        state["best_val"] = math.inf
        (out_dir / "best.pt").unlink(missing_ok=True)
    state["best_val"], state["val_sets"] = min(state["best_val"], start_val), val_sets
    net.train()
    while time.perf_counter() < deadline and (cfg.steps is None or state["step"] - step0 < cfg.steps):
        done = max((state["step"] - step0) / cfg.steps if cfg.steps else 0.0, (time.perf_counter() - t0) / (deadline - t0))
        for g in opt.param_groups:
            g["lr"] = warmup_cosine(cfg.lr, state["step"] - step0, cfg.warmup_steps, done, cfg.min_lr_fraction)
        feats, target, present = sample_batch(seqs, starts, pool, corruption, cfg.window, cfg.ref, cfg.batch, rng)
        x, target = torch.from_numpy(feats), torch.from_numpy(target)
        if cfg.dense > 0:
            err = torch.linalg.vector_norm(net.forward_all(x) - target, dim=-1).mean(-1)  # [B, W]
            loss = err[:, cfg.ref].mean()
            w = torch.from_numpy(present)
            total = (1 - cfg.dense) * loss + cfg.dense * (err * w).sum() / w.sum()
        else:
            loss = total = torch.linalg.vector_norm(net(x) - target[:, cfg.ref], dim=-1).mean()
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        losses.append(float(loss.detach()))
        state["step"] += 1
        if state["step"] % cfg.val_every == 0:
            v = validate()
            if v < state["best_val"]:
                state["best_val"] = v
                torch.save({"model": net.state_dict(), "config": asdict(cfg), "step": state["step"], "val": v,
                            "val_sets": val_sets}, out_dir / "best.pt")
            state["rng"] = rng.bit_generator.state
            torch.save({"model": net.state_dict(), "optim": opt.state_dict(), "config": asdict(cfg), "state": state},
                       ckpt)
    run = {"command": command, "steps": state["step"] - step0, "from_step": step0, "lr": cfg.lr,
           **({"warmup_steps": cfg.warmup_steps, "min_lr_fraction": cfg.min_lr_fraction}
              if (cfg.warmup_steps, cfg.min_lr_fraction) != (0, 1.0) else {}),
           "minutes": round((time.perf_counter() - t0) / 60, 1), "start_val_mpjpe_cm": round(start_val, 4),
           "best_val_mpjpe_cm": round(state["best_val"], 4), "val_sets": val_sets}
    state["runs"].append(run)
    state["rng"] = rng.bit_generator.state
    torch.save({"model": net.state_dict(), "optim": opt.state_dict(), "config": asdict(cfg), "state": state}, ckpt)
    plot_curves(state["history"], out_dir / "curves.png", f"MotionPrior ({cfg.mode}, {cfg.kind})")
    (out_dir / "history.json").write_text(json.dumps({"runs": state["runs"], "history": state["history"]}, indent=1))
    return run


def plot_curves(history: list[dict], path: Path, title: str) -> None:
    xs, nan = [h["step"] for h in history], float("nan")
    plot_panels(path, [
        Panel("MPJPE (cm), prior_val", xs, [("prior", [h["mpjpe_cm"] for h in history]),
                                           ("detector", [h["mpjpe_cm_detector"] for h in history]),
                                           ("prior, personalised", [h.get("personalised_cm", nan) for h in history]),
                                           ("personalised", [h.get("personalised_cm_detector", nan) for h in history])]),
        Panel("legs (cm), prior_val", xs, [("knees", [h["knees_cm"] for h in history]),
                                          ("ankles/toes", [h["ankles_toes_cm"] for h in history])]),
        Panel("train loss (cm)", xs, [("train", [h["train_loss_cm"] or float("nan") for h in history])]),
    ], title)


def export_onnx(checkpoint: Path, out: Path | None = None, runs: list[dict] | None = None, blend: float = 1.0,
                history: list[dict] | None = None, smooth: float = 0.0, blend_legs: float | None = None,
                smooth_slow: float = 0.0, smooth_speed: float = 1.0, euro_cutoff: float = 0.0,
                euro_beta: float = 0.0) -> Path:
    """A best.pt -> the ONNX prior (input ``window`` [B, W, F], output ``joints`` [B, 25, 3]) with its metadata
    (the runs and the validation history too, so that a later run can start from this file)."""
    if not checkpoint.is_file():
        raise NotFoundError(f"no motion prior checkpoint {checkpoint}")
    saved = torch.load(checkpoint, weights_only=False)
    cfg = PriorConfig(**saved["config"])
    blend_legs = blend if blend_legs is None else blend_legs
    # before anything is written
    _check_settings(cfg.mode, blend, smooth, blend_legs, smooth_slow, smooth_speed, euro_cutoff, euro_beta)
    net = build_net(cfg)
    net.load_state_dict(saved["model"])
    net.eval()
    out = out or prior_path(cfg.mode)
    out.parent.mkdir(parents=True, exist_ok=True)
    x = torch.zeros(2, cfg.window, FEATURES)
    torch.onnx.export(net, (x,), str(out), input_names=["window"], output_names=["joints"],
                      dynamic_axes={"window": {0: "batch"}, "joints": {0: "batch"}}, opset_version=17, dynamo=False)
    model = onnx.load(str(out))
    meta = {"format_version": FORMAT_VERSION, "mode": cfg.mode, "kind": cfg.kind, "window": cfg.window, "ref": cfg.ref,
            "causal_conv": cfg.causal_conv,
            "step": saved["step"], "val_mpjpe_cm": round(saved["val"], 4), "blend": blend, "blend_legs": blend_legs,
            "smooth": smooth, "smooth_slow": smooth_slow, "smooth_speed": smooth_speed, "euro_cutoff": euro_cutoff,
            "euro_beta": euro_beta, "runs": runs or [], "history": history or []}
    model.metadata_props.add(key=META_KEY, value=json.dumps(meta))
    onnx.save(model, str(out))
    return out


def _check_settings(mode: str, blend: float, smooth: float, blend_legs: float | None = None,
                    smooth_slow: float = 0.0, smooth_speed: float = 1.0, euro_cutoff: float = 0.0,
                    euro_beta: float = 0.0) -> None:
    for name, w in (("blend", blend), ("blend_legs", blend if blend_legs is None else blend_legs)):
        if not 0.0 <= w <= 1.0:
            raise InvalidInputError(f"{name} must be in [0, 1], got {w}")
    for name, v in (("smooth", smooth), ("smooth_slow", smooth_slow)):
        if v < 0 or (v > 0 and mode != "windowed"):
            raise InvalidInputError(f"{name} must be ≥ 0 frames, and 0 for a {mode} prior (only the windowed one may "
                                    f"read future frames); got {v}")
    if not smooth_speed > 0:
        raise InvalidInputError(f"smooth_speed must be > 0 cm a frame, got {smooth_speed}")
    if euro_cutoff < 0 or euro_beta < 0 or ((euro_cutoff > 0 or euro_beta > 0) and mode != "causal"):
        raise InvalidInputError(f"the One Euro filter (cutoff {euro_cutoff}, beta {euro_beta}) needs values ≥ 0, and "
                                f"is the causal prior's (the windowed one filters with --smooth)")


def write_settings(path: Path, command: str, blend: float | None = None, smooth: float | None = None,
                   blend_legs: float | None = None, smooth_slow: float | None = None,
                   smooth_speed: float | None = None, euro_cutoff: float | None = None,
                   euro_beta: float | None = None) -> dict:
    """Change a prior's runtime settings (the blends, the windowed temporal filter) in its ONNX metadata, the
    weights untouched; the change is appended to the metadata's ``settings`` log. -> the new metadata.
    ``blend_legs`` not given: unchanged where it was set apart from ``blend``, else it follows ``blend``."""
    if not path.is_file():
        raise NotFoundError(f"no motion prior {path}")
    model = onnx.load(str(path))
    entry = next((p for p in model.metadata_props if p.key == META_KEY), None)
    if entry is None:
        raise InvalidInputError(f"{path} has no {META_KEY} metadata: not a motion prior")
    meta = json.loads(entry.value)
    old_blend = float(meta.get("blend", 1.0))
    blend = old_blend if blend is None else blend
    if blend_legs is None:
        old_legs = float(meta.get("blend_legs", old_blend))
        blend_legs = blend if old_legs == old_blend else old_legs
    smooth = float(meta.get("smooth", 0.0)) if smooth is None else smooth
    smooth_slow = float(meta.get("smooth_slow", 0.0)) if smooth_slow is None else smooth_slow
    smooth_speed = float(meta.get("smooth_speed", 1.0)) if smooth_speed is None else smooth_speed
    euro_cutoff = float(meta.get("euro_cutoff", 0.0)) if euro_cutoff is None else euro_cutoff
    euro_beta = float(meta.get("euro_beta", 0.0)) if euro_beta is None else euro_beta
    _check_settings(meta["mode"], blend, smooth, blend_legs, smooth_slow, smooth_speed, euro_cutoff, euro_beta)
    new = {"blend": blend, "blend_legs": blend_legs, "smooth": smooth, "smooth_slow": smooth_slow,
           "smooth_speed": smooth_speed, "euro_cutoff": euro_cutoff, "euro_beta": euro_beta}
    meta.update(new)
    meta.setdefault("settings", []).append({"command": command, **new})
    entry.value = json.dumps(meta)
    onnx.save(model, str(path))
    return meta
