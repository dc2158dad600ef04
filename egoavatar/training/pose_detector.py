"""EgoPoseDetector training: studio datasets -> generic pretraining -> personalisation -> ONNX -> evaluation.

Targets per frame (from a studio dataset): the network-input crop of the ego image, the body
silhouette without the headset (labels 1..10) at 1/2 of the input, the 25 joints in the ego camera
frame (``inverse(head_pose) · joints_world``) and their crop pixels. Losses: heatmap KL to a
Gaussian at the target pixel and soft-argmax L1 (both in heatmap pixels, joints inside the crop),
distance L1 (m), 3D joint error (m), silhouette BCE + Dice. A run directory holds ``last.pt``
(resume), ``best.pt`` (lowest validation loss), ``log.jsonl`` and ``curves.png``.
"""

from __future__ import annotations

import datetime
import json
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import onnx
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file
from torch import Tensor

from egoavatar.bundle import append_to_component, register_component
from egoavatar.cameras import Camera
from egoavatar.character.skeleton import KEYPOINT_MIRROR, LEG_JOINTS, NUM_KEYPOINTS
from egoavatar.dataset import StudioDataset, body_mask, find_datasets
from egoavatar.errors import ArtifactError, InvalidInputError
from egoavatar.evaluation.pose import evaluate_model
from egoavatar.paths import REPO_ROOT, repo_relative
from egoavatar.pose_detector import (
    CROP_FRACTION,
    HEATMAP_STRIDE,
    META_KEY,
    OUTPUT_NAMES,
    SILHOUETTE_STRIDE,
    CropSpec,
    NetConfig,
    PoseNet,
    generic_model_path,
    mirror_is_exact,
    model_metadata,
)
from egoavatar.training.curves import Panel, plot_panels
from egoavatar.training.schedule import warmup_cosine

CHAIN_KEY = "egoavatar.training_chain"  # safetensors metadata: the runs and per-epoch history a model came from
Log = Callable[[str], None]


# ----------------------------------------------------------------------------- data
@dataclass
class FrameSet:
    """Network-ready frames of one or more studio datasets, in memory."""

    images: np.ndarray  # [N, S, S, 3] uint8 RGB crops
    silhouettes: np.ndarray  # [N, S/2, S/2] uint8, 255 = body (soft at edges)
    joints_cam: np.ndarray  # [N, 25, 3] float32 ego camera frame, metres
    uv: np.ndarray  # [N, 25, 2] float32 crop pixels
    source: list[str] = field(default_factory=list)  # "dataset_dir:frame"

    def __len__(self) -> int:
        return len(self.images)

    def take(self, idx: np.ndarray) -> FrameSet:
        return FrameSet(self.images[idx], self.silhouettes[idx], self.joints_cam[idx], self.uv[idx],
                        [self.source[i] for i in idx])

    @staticmethod
    def concat(sets: list[FrameSet]) -> FrameSet:
        return FrameSet(np.concatenate([s.images for s in sets]), np.concatenate([s.silhouettes for s in sets]),
                        np.concatenate([s.joints_cam for s in sets]), np.concatenate([s.uv for s in sets]),
                        [n for s in sets for n in s.source])


def load_frames(dataset: Path, size: int, crop_fraction: float = CROP_FRACTION, every: int = 1,
                limit: int | None = None) -> tuple[FrameSet, CropSpec, Camera]:
    """Every ``every``-th frame (at most ``limit``) of a studio dataset as network-ready arrays."""
    dataset = Path(dataset)
    ds = StudioDataset(dataset)
    cam = ds.ego_camera
    spec = CropSpec.for_camera(cam, size, crop_fraction)
    joints_cam, kp2d, _ = ds.ego_joints()
    frames = np.arange(0, len(joints_cam), max(1, every))[:limit]
    half = size // SILHOUETTE_STRIDE
    images = np.empty((len(frames), size, size, 3), dtype=np.uint8)
    sils = np.empty((len(frames), half, half), dtype=np.uint8)
    for k, i in enumerate(frames):
        bgr = cv2.imread(str(dataset / "images" / "ego" / f"{i:06d}.jpg"), cv2.IMREAD_COLOR)
        lab = cv2.imread(str(dataset / "labels" / "ego" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        if bgr is None or lab is None:
            raise InvalidInputError(f"{dataset}: frame {i} image or label is missing or unreadable")
        images[k] = spec.crop(bgr[:, :, ::-1])
        body = spec.crop(body_mask(lab).astype(np.float32), cv2.INTER_AREA)
        sils[k] = np.round(255 * cv2.resize(body, (half, half), interpolation=cv2.INTER_AREA)).astype(np.uint8)
    uv = spec.to_crop(kp2d[frames]).astype(np.float32)
    return FrameSet(images, sils, joints_cam[frames], uv, [f"{dataset}:{i}" for i in frames]), spec, cam


def same_rig(a: Camera, b: Camera) -> bool:
    """Two crop cameras of the same ego rig (intrinsics and distortion)."""
    return bool(np.allclose(a.K, b.K, atol=1e-3) and np.allclose(a.D, b.D))


def load_many(datasets: list[Path], size: int, crop_fraction: float = CROP_FRACTION, every: int = 1,
              limit: int | None = None) -> tuple[FrameSet, Camera]:
    """Several datasets of the same ego rig -> one FrameSet and the crop camera."""
    sets, crop_cam = [], None
    for d in datasets:
        fs, spec, cam = load_frames(d, size, crop_fraction, every, limit)
        cc = spec.crop_camera(cam)
        if crop_cam is not None and not same_rig(cc, crop_cam):
            raise InvalidInputError(f"{d}: its ego camera differs from the other datasets' (crop K {cc.K.tolist()})")
        crop_cam = crop_cam or cc
        sets.append(fs)
    if crop_cam is None:
        raise InvalidInputError("no datasets given")
    return FrameSet.concat(sets), replace_pose(crop_cam)


def replace_pose(cam: Camera) -> Camera:
    """The same camera at the identity pose."""
    return Camera(cam.name, cam.model, cam.width, cam.height, cam.K, np.eye(4), cam.D, cam.fov_deg)


def to_batch(fs: FrameSet, idx: np.ndarray) -> dict[str, Tensor]:
    """Frames idx -> tensors: image [B,3,S,S] in [0,1], silhouette [B,1,S/2,S/2], joints [B,J,3], uv [B,J,2]."""
    return {"image": torch.from_numpy(fs.images[idx]).permute(0, 3, 1, 2).float() / 255.0,
            "silhouette": torch.from_numpy(fs.silhouettes[idx]).unsqueeze(1).float() / 255.0,
            "joints": torch.from_numpy(fs.joints_cam[idx]).float(), "uv": torch.from_numpy(fs.uv[idx]).float()}


def mirror_permutation() -> np.ndarray:
    """[25] joint index of each joint's left/right counterpart (itself for the neck)."""
    return np.asarray(KEYPOINT_MIRROR)


def mirror_joints(joints: Tensor, uv: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Camera-frame joints [B, J, 3] and crop pixels [B, J, 2] of a crop -> those of its left-right mirror (x negated,
    u -> size − 1 − u, left and right swapped)."""
    perm = torch.from_numpy(mirror_permutation())
    j, p = joints[:, perm], uv[:, perm]
    return torch.cat([-j[..., :1], j[..., 1:]], dim=-1), torch.cat([(size - 1) - p[..., :1], p[..., 1:]], dim=-1)


def augment(batch: dict[str, Tensor], gen: torch.Generator, rotate_deg: float, size: int,
            mirror: bool = False) -> dict[str, Tensor]:
    """Colour jitter and noise; an in-plane rotation about the principal point (exact for fx = fy, centred c);
    with ``mirror``, half of the frames flipped left-right with the joints' x negated and left/right swapped (a
    mirrored person doing the mirrored motion: doubles the poses; exact only for ``mirror_is_exact`` cameras)."""
    img = batch["image"]
    B = img.shape[0]
    if mirror:
        flip = torch.rand(B, generator=gen) < 0.5
        if bool(flip.any()):
            batch = dict(batch)
            batch["image"] = torch.where(flip[:, None, None, None], batch["image"].flip(-1), batch["image"])
            batch["silhouette"] = torch.where(flip[:, None, None, None], batch["silhouette"].flip(-1),
                                              batch["silhouette"])
            j, uv = mirror_joints(batch["joints"], batch["uv"], size)
            batch["joints"] = torch.where(flip[:, None, None], j, batch["joints"])
            batch["uv"] = torch.where(flip[:, None, None], uv, batch["uv"])
            img = batch["image"]

    def u(lo: float, hi: float, *shape: int) -> Tensor:
        return lo + (hi - lo) * torch.rand(B, *shape, generator=gen)

    gray = img.mean(dim=1, keepdim=True)
    img = gray + (img - gray) * u(0.6, 1.4, 1, 1, 1)  # saturation
    img = (img - 0.5) * u(0.7, 1.3, 1, 1, 1) + 0.5 + u(-0.15, 0.15, 1, 1, 1)  # contrast, brightness
    img = img * u(0.9, 1.1, 3, 1, 1) + 0.02 * u(0, 1, 1, 1, 1) * torch.randn(img.shape, generator=gen)
    out = dict(batch, image=img.clamp(0, 1))
    if rotate_deg > 0:
        a = torch.deg2rad(u(-rotate_deg, rotate_deg))
        c, s = torch.cos(a), torch.sin(a)
        R = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # [B, 2, 2]
        theta = torch.cat([R.transpose(1, 2), torch.zeros(B, 2, 1)], dim=2)  # output -> input sampling
        for key in ("image", "silhouette"):
            x = out[key]
            grid = F.affine_grid(theta, list(x.shape), align_corners=False)
            out[key] = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        centre = (size - 1) / 2
        out["uv"] = (batch["uv"] - centre) @ R.transpose(1, 2) + centre
        j = batch["joints"]
        out["joints"] = torch.cat([j[..., :2] @ R.transpose(1, 2), j[..., 2:]], dim=-1)
    return out


# ----------------------------------------------------------------------------- losses
@dataclass(frozen=True)
class LossWeights:
    heatmap: float = 1.0
    soft_argmax: float = 0.1  # per heatmap pixel
    depth: float = 10.0  # per metre
    joints: float = 10.0  # per metre
    silhouette: float = 1.0
    sigma_px: float = 1.5  # Gaussian target, heatmap pixels
    # the knees', ankles' and toes' share of the joint terms against the other joints' (1: all equal); the per-joint
    # weights are normalised to mean 1, so this moves emphasis to the legs without scaling the loss
    legs: float = 1.0
    # the flip-test teacher's share of the loss, in [0, 1] (``flip_teacher_targets``): one pass of the network learns
    # the merged outputs of its starting weights on the crop and its mirror, so that it can run without the flip
    # test; its terms are the ground truth's but the heatmap's, with the same weights (0: off)
    flip_distill: float = 0.0


def joint_weights(w: LossWeights) -> Tensor:  # [J], mean 1
    """Per-joint weights of the heatmap, 2D, depth and 3D terms: ``w.legs`` on the knees, ankles and toes."""
    jw = torch.ones(NUM_KEYPOINTS)
    jw[list(LEG_JOINTS)] = float(w.legs)
    return jw / jw.mean()


def gaussian_targets(
    xy: Tensor, H: int, W: int, sigma: float,  # [B, J, 2] heatmap pixels
) -> Tensor:  # [B, J, H, W] normalised to sum 1
    """Normalised Gaussian heatmaps at sub-pixel positions."""
    xs = torch.arange(W, dtype=xy.dtype)
    ys = torch.arange(H, dtype=xy.dtype)
    gx = torch.exp(-0.5 * ((xs - xy[..., 0:1]) / sigma) ** 2)  # [B, J, W]
    gy = torch.exp(-0.5 * ((ys - xy[..., 1:2]) / sigma) ** 2)  # [B, J, H]
    g = gy.unsqueeze(-1) * gx.unsqueeze(-2)
    return g / g.flatten(2).sum(-1).clamp_min(1e-12)[..., None, None]


@torch.no_grad()
def flip_teacher_targets(teacher: PoseNet, image: Tensor) -> dict[str, Tensor]:
    """The flip test of a frozen network on a batch [B, 3, S, S] (``merge_flipped`` in torch: the crop and its mirror
    as one batch, the mirror's outputs taken back through the mirror and averaged) -> teacher targets ``t_joints``
    [B, J, 3], ``t_uv`` [B, J, 2], ``t_distance`` [B, J], ``t_silhouette`` [B, 1, S/2, S/2] in [0, 1]."""
    teacher.eval()
    B, S = image.shape[0], image.shape[-1]
    joints, _conf, sil, uv, distance = teacher(torch.cat([image, image.flip(-1)]))
    perm = torch.from_numpy(mirror_permutation())
    jm, uvm = mirror_joints(joints[B:], uv[B:], S)
    return {"t_joints": 0.5 * (joints[:B] + jm), "t_uv": 0.5 * (uv[:B] + uvm),
            "t_distance": 0.5 * (distance[:B] + distance[B:, perm]), "t_silhouette": 0.5 * (sil[:B] + sil[B:].flip(-1))}


def pose_loss(net: PoseNet, batch: dict[str, Tensor], w: LossWeights = LossWeights()) -> tuple[Tensor, dict[str, float]]:
    """Weighted training loss and its parts (floats; ``mpjpe_cm`` for monitoring). A batch with teacher targets
    (``flip_teacher_targets``) and ``w.flip_distill`` > 0 adds their joint, 2D, distance and silhouette terms."""
    hm, dist_map, sil = net.features(batch["image"])
    joints, _conf, uv, distance = net.decode(hm, dist_map)
    H, W = hm.shape[-2:]
    xy_t = (batch["uv"] + 0.5) / HEATMAP_STRIDE - 0.5
    inside = ((xy_t[..., 0] >= 0) & (xy_t[..., 0] <= W - 1) & (xy_t[..., 1] >= 0) & (xy_t[..., 1] <= H - 1)).float()
    n_in = inside.sum().clamp_min(1.0)
    target = gaussian_targets(xy_t.clamp(0, W - 1), H, W, w.sigma_px)
    logp = torch.log_softmax(hm.flatten(2), dim=-1)
    t = target.flatten(2)
    kl = (t * (torch.log(t.clamp_min(1e-12)) - logp)).sum(-1)
    jw = joint_weights(w).to(kl.dtype)
    l_hm = (kl * inside * jw).sum() / n_in
    xy = (uv + 0.5) / HEATMAP_STRIDE - 0.5
    l_2d = ((xy - xy_t).abs().sum(-1) * inside * jw).sum() / n_in
    l_depth = ((distance - batch["joints"].norm(dim=-1)).abs() * jw).mean()
    err = (joints - batch["joints"]).norm(dim=-1)
    l_3d = (err * jw).mean()
    st = batch["silhouette"]
    l_bce = F.binary_cross_entropy_with_logits(sil, st)
    p = torch.sigmoid(sil)
    l_dice = 1.0 - (2 * (p * st).sum((1, 2, 3)) + 1.0) / (p.sum((1, 2, 3)) + st.sum((1, 2, 3)) + 1.0)
    l_sil = l_bce + l_dice.mean()
    total = w.heatmap * l_hm + w.soft_argmax * l_2d + w.depth * l_depth + w.joints * l_3d + w.silhouette * l_sil
    named = [("loss", total), ("heatmap", l_hm), ("soft_argmax_px", l_2d), ("depth_m", l_depth), ("joints_m", l_3d),
             ("silhouette", l_sil)]
    if w.flip_distill > 0 and "t_joints" in batch:
        t_xy = (batch["t_uv"] + 0.5) / HEATMAP_STRIDE - 0.5
        d_3d = ((joints - batch["t_joints"]).norm(dim=-1) * jw).mean()
        d_2d = ((xy - t_xy).abs().sum(-1) * jw).mean()
        d_depth = ((distance - batch["t_distance"]).abs() * jw).mean()
        d_sil = F.binary_cross_entropy_with_logits(sil, batch["t_silhouette"])
        l_t = w.soft_argmax * d_2d + w.depth * d_depth + w.joints * d_3d + w.silhouette * d_sil
        total = (1.0 - w.flip_distill) * total + w.flip_distill * l_t
        named[0] = ("loss", total)
        named.append(("teacher_joints_m", d_3d))
    parts = {k: float(v.detach()) for k, v in named}
    parts["mpjpe_cm"] = float(err.detach().mean()) * 100.0  # unweighted, whatever ``w.legs``
    return total, parts


def train_step(net: PoseNet, opt: torch.optim.Optimizer, batch: dict[str, Tensor],
               w: LossWeights = LossWeights()) -> dict[str, float]:
    """One optimiser step on one batch."""
    net.train()
    loss, parts = pose_loss(net, batch, w)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
    opt.step()
    return parts


# ----------------------------------------------------------------------------- training runs
@dataclass
class TrainConfig:
    """One training run (pretraining or personalisation)."""

    epochs: int = 30
    batch: int = 32
    lr: float = 1e-3
    min_lr_fraction: float = 0.05  # cosine decay to lr × this
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    size: int = 256
    crop_fraction: float = CROP_FRACTION
    every: int = 1  # use every n-th frame of each dataset
    limit: int | None = None  # at most this many frames per dataset
    val_fraction: float = 0.1  # generic: this share of the datasets (≥ 1); one dataset: its last frames
    val_max_frames: int = 256
    augment: bool = True
    rotate_deg: float = 10.0
    mirror: bool = True  # left-right flips (only used when the crop camera makes them exact)
    max_minutes: float | None = None  # training-time budget over all resumes
    # personalisation: frames of the generic set mixed into the subject's training frames ("rehearsal": the
    # subject's few motions alone pull the detector away from the pose variety pretraining gave it)
    rehearsal_frames: int = 0
    seed: int = 0
    threads: int = 2
    net: NetConfig = field(default_factory=NetConfig)
    weights: LossWeights = field(default_factory=LossWeights)


RECIPES: dict[str, dict[str, TrainConfig]] = {
    # proves code, export and evaluation in a few minutes; numbers are meaningless
    "tiny": {"pretrain": TrainConfig(epochs=3, batch=8, lr=1e-3, warmup_steps=5, limit=24, val_max_frames=16),
             "personalize": TrainConfig(epochs=2, batch=8, lr=3e-4, warmup_steps=0, limit=48, rotate_deg=0.0,
                                        val_max_frames=16)},
    # ≤ 90 min / ≤ 20 min of training on 2 CPU cores
    "default": {"pretrain": TrainConfig(epochs=40, batch=16, lr=1e-3, warmup_steps=50, max_minutes=88.0),
                "personalize": TrainConfig(epochs=20, batch=16, lr=2e-4, warmup_steps=0, rotate_deg=0.0,
                                           min_lr_fraction=0.1, max_minutes=19.0)},
}


def recipe(name: str, stage: str, **overrides) -> TrainConfig:
    """A training recipe's config for ``stage`` (pretrain | personalize) with overrides (None = keep)."""
    try:
        cfg = RECIPES[name][stage]
    except KeyError:
        raise InvalidInputError(f"unknown recipe/stage {name}/{stage}; recipes: {', '.join(RECIPES)}") from None
    return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


def split_train_val(datasets: list[Path], fs_loader: Callable[[list[Path]], tuple[FrameSet, Camera]],
                    cfg: TrainConfig) -> tuple[FrameSet, FrameSet, Camera]:
    """Several datasets: hold out whole datasets; one dataset: hold out its last frames."""
    if len(datasets) > 1:
        n_val = max(1, round(cfg.val_fraction * len(datasets)))
        train, cam = fs_loader(datasets[:-n_val])
        val, _ = fs_loader(datasets[-n_val:])
    else:
        allf, cam = fs_loader(datasets)
        n_val = max(1, round(cfg.val_fraction * len(allf)))
        train, val = allf.take(np.arange(len(allf) - n_val)), allf.take(np.arange(len(allf) - n_val, len(allf)))
    if len(val) > cfg.val_max_frames:
        val = val.take(np.linspace(0, len(val) - 1, cfg.val_max_frames).round().astype(int))
    return train, val, cam


def build_net(crop_camera: Camera, cfg: NetConfig, seed: int) -> PoseNet:
    torch.manual_seed(seed)
    return PoseNet(crop_camera, cfg)


def _lr(cfg: TrainConfig, step: int, total: int, time_fraction: float = 0.0) -> float:
    """Linear warm-up, then cosine decay over the steps or, when larger, the spent share of the time budget."""
    t = max((step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps), time_fraction)
    return warmup_cosine(cfg.lr, step, cfg.warmup_steps, t, cfg.min_lr_fraction)


@torch.no_grad()
def validate(net: PoseNet, val: FrameSet, w: LossWeights, batch: int = 32) -> dict[str, float]:
    """Mean loss parts over a frame set (eval mode)."""
    net.eval()
    acc: dict[str, float] = {}
    for s in range(0, len(val), batch):
        idx = np.arange(s, min(s + batch, len(val)))
        _, parts = pose_loss(net, to_batch(val, idx), w)
        for k, v in parts.items():
            acc[k] = acc.get(k, 0.0) + v * len(idx)
    return {k: v / len(val) for k, v in acc.items()}


def _net_from_dict(d: dict) -> NetConfig:
    return NetConfig(size=int(d["size"]), widths=tuple(d["widths"]), blocks=tuple(d["blocks"]),
                     transformer_layers=int(d["transformer_layers"]), heads=int(d["heads"]), decoder=int(d["decoder"]))


def load_weights(path: Path) -> tuple[dict[str, Tensor], NetConfig, dict]:
    """A checkpoint (.pt) or exported weights (.safetensors) -> state dict, net config, metadata."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"pose detector weights {path} do not exist")
    try:
        if path.suffix == ".safetensors":
            with safe_open(str(path), "pt") as fh:
                meta = json.loads(fh.metadata()[META_KEY])
                state = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 (safe_open has no __iter__)
                state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
        else:
            ck = torch.load(path, map_location="cpu", weights_only=False)
            state, meta = ck["model"], ck["meta"]
    except (OSError, KeyError, RuntimeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"cannot read pose detector weights {path}: {exc}") from None
    return state, _net_from_dict({"size": meta["size"], **meta["net"]}), meta


def train(cfg: TrainConfig, datasets: list[Path], out_dir: Path, init: Path | None = None, resume: bool = True,
          log: Log = print, stage: str = "pretrain", rehearsal: Path | None = None,
          val_datasets: list[Path] | None = None) -> Path:
    """Train (or resume) into ``out_dir``; returns the best checkpoint's path. ``rehearsal``: a generic data
    directory, ``cfg.rehearsal_frames`` of whose frames join the training frames (never the validation).
    ``val_datasets``: validate on these (motions outside the training data) instead of held-out training frames."""
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg, datasets, Path(out_dir), init, resume, log, stage, rehearsal, val_datasets)
    finally:
        torch.set_num_threads(threads)


def dataset_frames(dataset: Path) -> int:
    """How many frames a studio dataset holds."""
    try:
        return int(json.loads((Path(dataset) / "dataset.json").read_text())["frames"])
    except (OSError, KeyError, ValueError) as exc:
        raise InvalidInputError(f"{dataset}: cannot read dataset.json ({exc})") from None


def load_rehearsal(root: Path, frames: int, cfg: TrainConfig, crop_cam: Camera) -> FrameSet:
    """About ``frames`` frames spread evenly over every dataset under ``root`` (same ego rig as ``crop_cam``)."""
    datasets = find_datasets(root)
    counts = [dataset_frames(d) for d in datasets]
    every = max(1, sum(counts) // max(1, frames))
    fs, cam = load_many(datasets, cfg.size, cfg.crop_fraction, every)
    if not same_rig(cam, crop_cam):
        raise InvalidInputError(f"rehearsal data {root}: its ego camera differs from the subject's")
    return fs


def _train(cfg: TrainConfig, datasets: list[Path], out_dir: Path, init: Path | None, resume: bool, log: Log,
           stage: str, rehearsal: Path | None = None, val_datasets: list[Path] | None = None) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    t_load = time.perf_counter()
    if val_datasets:
        train_fs, crop_cam = load_many(datasets, cfg.size, cfg.crop_fraction, cfg.every, cfg.limit)
        val_fs, val_cam = load_many(val_datasets, cfg.size, cfg.crop_fraction)
        if not same_rig(val_cam, crop_cam):
            raise InvalidInputError("the validation data's ego camera differs from the training data's")
        if len(val_fs) > cfg.val_max_frames:
            val_fs = val_fs.take(np.linspace(0, len(val_fs) - 1, cfg.val_max_frames).round().astype(int))
    else:
        train_fs, val_fs, crop_cam = split_train_val(
            datasets, lambda ds: load_many(ds, cfg.size, cfg.crop_fraction, cfg.every, cfg.limit), cfg)
    if cfg.rehearsal_frames > 0:
        if rehearsal is None:
            raise InvalidInputError("rehearsal_frames > 0 needs the generic data (--rehearsal DIR)")
        extra = load_rehearsal(rehearsal, cfg.rehearsal_frames, cfg, crop_cam)
        log(f"{stage}: + {len(extra)} rehearsal frames of {rehearsal}")
        train_fs = FrameSet.concat([train_fs, extra])
    log(f"{stage}: {len(train_fs)} train / {len(val_fs)} val frames from {len(datasets)} dataset(s) "
        f"in {time.perf_counter() - t_load:.0f} s")
    net_cfg = replace(cfg.net, size=cfg.size)
    if init is not None:
        state, init_cfg, _ = load_weights(init)
        if init_cfg != net_cfg:
            log(f"using the initial weights' network config {init_cfg}")
            net_cfg = init_cfg
    net = build_net(crop_cam, net_cfg, cfg.seed)
    if init is not None:
        net.load_state_dict(state)
    teacher = None
    if cfg.weights.flip_distill > 0:
        if init is None or not mirror_is_exact(crop_cam):
            raise InvalidInputError("flip distillation needs starting weights (--init or a committed detector) and a "
                                    "crop camera that mirroring maps onto itself")
        teacher = build_net(crop_cam, net_cfg, cfg.seed)
        teacher.load_state_dict(state)
        teacher.requires_grad_(False)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    # a network distilled from its flip test runs in one pass: the detector's default then (EgoPoseDetector)
    meta = model_metadata(crop_cam, net_cfg, cfg.crop_fraction,
                          {"stage": stage, **({"flip_test": False} if teacher is not None else {})})
    steps_per_epoch = max(1, len(train_fs) // cfg.batch)
    total = steps_per_epoch * cfg.epochs
    state = {"epoch": 0, "step": 0, "seconds": 0.0, "history": [], "best": math.inf}
    last, best = out_dir / "last.pt", out_dir / "best.pt"
    if resume and last.is_file():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        state = ck["state"]
        log(f"resumed {last} at epoch {state['epoch']} step {state['step']} ({state['seconds'] / 60:.1f} min)")

    def save(path: Path) -> None:
        torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "state": state, "meta": meta,
                    "config": asdict(cfg)}, path)

    budget_s = cfg.max_minutes * 60 if cfg.max_minutes else math.inf
    mirror = cfg.mirror and mirror_is_exact(crop_cam)
    if cfg.mirror and not mirror:
        log("left-right flips are off: the crop camera is not symmetric (cx off-centre or fx ≠ fy)")
    stopped = False
    while state["epoch"] < cfg.epochs and not stopped:
        epoch = state["epoch"]
        order = np.random.default_rng([cfg.seed, epoch]).permutation(len(train_fs))
        start = state["step"] - epoch * steps_per_epoch  # > 0 when resuming mid-epoch
        sums: dict[str, float] = {}
        n = 0
        t_epoch = time.perf_counter()
        for k in range(start, steps_per_epoch):
            t0 = time.perf_counter()
            idx = np.sort(order[k * cfg.batch:(k + 1) * cfg.batch])
            batch = to_batch(train_fs, idx)
            if cfg.augment:
                gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + state["step"])
                batch = augment(batch, gen, cfg.rotate_deg, cfg.size, mirror)
            if teacher is not None:
                batch.update(flip_teacher_targets(teacher, batch["image"]))
            for g in opt.param_groups:
                g["lr"] = _lr(cfg, state["step"], total, state["seconds"] / budget_s)
            parts = train_step(net, opt, batch, cfg.weights)
            if not math.isfinite(parts["loss"]):
                raise InvalidInputError(f"training diverged at step {state['step']} (loss {parts['loss']})")
            for key, v in parts.items():
                sums[key] = sums.get(key, 0.0) + v
            n += 1
            state["step"] += 1
            state["seconds"] += time.perf_counter() - t0
            if state["seconds"] > budget_s:
                stopped = True
                break
        if n == 0:
            break
        finished = not stopped or state["step"] % steps_per_epoch == 0
        if finished:
            state["epoch"] += 1
        val = validate(net, val_fs, cfg.weights)
        row = {"epoch": epoch + 1, "step": state["step"], "minutes": state["seconds"] / 60,
               "lr": opt.param_groups[0]["lr"], "train": {k: v / n for k, v in sums.items()}, "val": val,
               "epoch_s": time.perf_counter() - t_epoch}
        state["history"].append(row)
        with open(out_dir / "log.jsonl", "a") as fh:
            fh.write(json.dumps(row) + "\n")
        log(f"epoch {epoch + 1}/{cfg.epochs} step {state['step']}: train loss {row['train']['loss']:.4f} "
            f"({row['train']['mpjpe_cm']:.1f} cm), val loss {val['loss']:.4f} ({val['mpjpe_cm']:.1f} cm), "
            f"{state['seconds'] / 60:.1f} min")
        if val["loss"] < state["best"]:
            state["best"] = val["loss"]
            save(best)
        save(last)
        plot_curves(state["history"], out_dir / "curves.png", f"{stage}: {out_dir.name}")
    if stopped:
        log(f"stopped by the {cfg.max_minutes} min budget at step {state['step']}/{total}")
    if not best.is_file():
        save(best)
    return best


# ----------------------------------------------------------------------------- curves (OpenCV; no matplotlib)
def plot_curves(history: list[dict], path: Path, title: str = "") -> None:
    """Train/val loss (log scale) and validation MPJPE per epoch, as a PNG."""
    ep = list(range(1, len(history) + 1))
    split = lambda key: [(s, [r[s][key] for r in history]) for s in ("train", "val")]  # noqa: E731
    plot_panels(path, [Panel("loss (log)", ep, split("loss"), True, "epoch"),
                       Panel("MPJPE cm", ep, split("mpjpe_cm"), False, "epoch")], title)


# ----------------------------------------------------------------------------- export
def export_onnx(checkpoint: Path, onnx_path: Path, weights_path: Path | None = None, opset: int = 17,
                half: bool = False, chain: dict | None = None) -> Path:
    """A checkpoint -> ONNX (dynamic batch, metadata for EgoPoseDetector) and optionally .safetensors weights
    (``half``: fp16, what resuming a training chain needs; ``chain``: its runs and curves, kept in the metadata)."""
    state, net_cfg, meta = load_weights(checkpoint)
    K = np.array(meta["K_crop"])
    crop_cam = Camera("ego_crop", "opencv_fisheye", net_cfg.size, net_cfg.size, K, np.eye(4), np.array(meta["D"]),
                      meta.get("fov_deg"))
    net = PoseNet(crop_cam, net_cfg)
    net.load_state_dict(state)
    net.eval()
    onnx_path = Path(onnx_path)
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    x = torch.rand(1, 3, net_cfg.size, net_cfg.size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (x,), str(onnx_path), opset_version=opset, input_names=["image"],
                          output_names=list(OUTPUT_NAMES), dynamic_axes={"image": {0: "batch"}}, dynamo=False)
    model = onnx.load(str(onnx_path))
    entry = model.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(meta)
    model.doc_string = "egoavatar EgoPoseDetector: image [B,3,S,S] RGB in [0,1] -> " + ", ".join(OUTPUT_NAMES)
    onnx.checker.check_model(model)
    onnx.save(model, str(onnx_path))
    if weights_path is not None:
        tensors = {k: (v.half() if half and v.is_floating_point() else v).contiguous() for k, v in state.items()}
        metadata = {META_KEY: json.dumps(meta), **({CHAIN_KEY: json.dumps(chain)} if chain is not None else {})}
        save_file(tensors, str(weights_path), metadata=metadata)
        Path(weights_path).chmod(0o644)  # safetensors writes 0600
    return onnx_path


# ----------------------------------------------------------------------------- training chains
def read_chain(weights: Path) -> dict:
    """The training chain stored with committed weights: ``runs`` (one summary per run) and ``history`` (every run's
    epochs, in order). Empty lists when the weights carry none."""
    weights = Path(weights)
    if weights.suffix == ".safetensors" and weights.is_file():
        with safe_open(str(weights), "pt") as fh:
            raw = (fh.metadata() or {}).get(CHAIN_KEY)
        if raw:
            return json.loads(raw)
    return {"runs": [], "history": []}


def run_history(run_dir: Path) -> list[dict]:
    """Every epoch row of a run directory (from last.pt, which carries the whole run)."""
    ck = torch.load(Path(run_dir) / "last.pt", map_location="cpu", weights_only=False)
    return list(ck["state"]["history"])


def extend_chain(chain: dict, run: dict, history: list[dict]) -> dict:
    """The chain with one more run appended (its epochs tagged with the run's number)."""
    n = len(chain["runs"]) + 1
    return {"runs": [*chain["runs"], {"run": n, **run}],
            "history": [*chain["history"], *({**row, "run": n} for row in history)]}


def plot_chain(chain: dict, path: Path, title: str = "") -> None:
    """Loss and validation MPJPE over every epoch of every run of a chain."""
    if chain["history"]:
        plot_curves(chain["history"], path, title + f" ({len(chain['runs'])} runs, {len(chain['history'])} epochs)")


def chain_run(cfg: TrainConfig, datasets: list[Path], target: Path, run_dir: Path, command: str, stage: str,
              init: Path | None, chain: dict, register: Callable[[str, list[dict]], None], curves: Path, title: str,
              val: list[Path] | None = None, rehearsal: Path | None = None, log: Log = print,
              resume: bool = True) -> dict:
    """One run of a detector's training chain: train from ``init`` (None: a fresh network), then adopt the result
    as ``target`` (the ONNX; its fp16 ``.safetensors`` beside it carry ``chain`` extended by this run) only when
    its MPJPE on ``val`` (studio datasets of motions outside the training data) is lower than the committed
    ``target``'s (no ``val``, or nothing committed: always). Adopting also calls ``register(command, runs)``
    (the artifact's manifest entry) and redraws ``curves`` over every run; a run that is not adopted is appended
    to the entry's ``rejected_runs`` (the entry named after ``target``'s stem). Returns the run's summary (``adopted``, validation figures, ``candidate`` ONNX)."""
    weights = target.with_suffix(".safetensors")
    val_sets = [d for v in (val or []) for d in find_datasets(v)]
    best = train(cfg, datasets, run_dir, init=init, resume=resume, log=log, stage=stage, rehearsal=rehearsal,
                 val_datasets=val_sets or None)
    candidate = export_onnx(best, run_dir / "candidate.onnx")
    history = run_history(run_dir)
    score = lambda model: sum(evaluate_model(model, v, cfg.threads)["mpjpe_cm"] for v in val) / len(val)  # noqa: E731
    new = score(candidate) if val else None
    old = score(target) if val and target.is_file() else None
    summary = {"command": command, "date": datetime.date.today().isoformat(),
               "data": sorted({str(d.parent if d.name.startswith("part_") else d) for d in datasets}),
               "frames": sum(dataset_frames(d) for d in datasets), "val": [str(v) for v in (val or [])],
               "init": None if init is None else repo_relative(init), "run_dir": str(run_dir),
               "steps": history[-1]["step"] if history else 0,
               "minutes": round(history[-1]["minutes"], 1) if history else 0.0,
               "val_mpjpe_cm": None if new is None else round(new, 3),
               "committed_val_mpjpe_cm": None if old is None else round(old, 3), "adopted": old is None or new < old}
    if not summary["adopted"]:  # kept on record beside the chain: what was tried, and why it is not committed
        append_to_component(target.parent, target.stem, "rejected_runs", summary)
        return {**summary, "candidate": str(candidate)}
    if chain["runs"] and chain["runs"][-1].get("run_dir") == str(run_dir):  # the same run resumed: replace it
        n = len(chain["runs"])
        chain = {"runs": chain["runs"][:-1], "history": [h for h in chain["history"] if h.get("run") != n]}
    chain = extend_chain(chain, summary, history)
    export_onnx(best, target, weights, half=True, chain=chain)
    register(command, chain["runs"])
    plot_chain(chain, curves, title)
    return {**summary, "run": len(chain["runs"]), "candidate": str(candidate), "curves": str(curves)}


def personalize(cfg: TrainConfig, datasets: list[Path], bundle_dir: Path, run_dir: Path, subject: str, command: str,
                init: Path | None = None, val: list[Path] | None = None, rehearsal: Path | None = None,
                log: Log = print, curves: Path | None = None, resume: bool = True) -> dict:
    """One run of a bundle's detector chain (``chain_run``): from ``init`` (default: the bundle's committed fp16
    weights, else the generic detector), adopted as the bundle's ``pose_detector`` (ONNX, fp16 weights carrying
    the chain, the manifest's ``runs``) when it validates better than the committed one."""
    target = bundle_dir / "pose_detector.onnx"
    committed = target.with_suffix(".safetensors")
    init_path = init or (committed if committed.is_file() else generic_model_path(".safetensors"))
    chain = read_chain(committed) if init_path == committed else {"runs": [], "history": []}
    log(f"personalize: from {init_path}" + (f" (a chain of {len(chain['runs'])} runs)" if chain["runs"] else ""))

    def register(cmd: str, runs: list[dict]) -> None:
        register_component(bundle_dir, "pose_detector", target.name, cmd, subject,
                           extra={"weights": committed.name, "runs": runs})

    curves = curves or REPO_ROOT / "docs" / "media" / f"pose_detector_{subject}_curves.png"
    return chain_run(cfg, datasets, target, run_dir, command, "personalize", init_path, chain, register, curves,
                     f"{subject} pose detector", val, rehearsal, log, resume)


def pretrain_chain(cfg: TrainConfig, datasets: list[Path], target: Path, run_dir: Path, command: str,
                   init: Path | None = None, fresh: bool = False, val: list[Path] | None = None, log: Log = print,
                   curves: Path | None = None, resume: bool = True) -> dict:
    """One run of the generic detector's chain (``chain_run``): from ``init`` (default: ``target``'s committed
    weights, so the pretraining accumulates over runs; ``fresh``: a new network and a new chain), continuing the
    chain ``init``'s weights carry; adopted as ``target`` when it validates better. The runs are registered in
    the manifest beside ``target`` (``assets/models/manifest.json`` for the shared generic detector)."""
    committed = target.with_suffix(".safetensors")
    if fresh and init is not None:
        raise InvalidInputError("--fresh starts a new network: give no --init with it")
    init_path = None if fresh else (init or (committed if committed.is_file() else None))
    chain = read_chain(init_path) if init_path is not None else {"runs": [], "history": []}
    log(f"pretrain: from {init_path or 'a fresh network'}"
        + (f" (a chain of {len(chain['runs'])} runs)" if chain["runs"] else ""))

    def register(cmd: str, runs: list[dict]) -> None:
        register_component(target.parent, target.stem, target.name, cmd, "shared",
                           extra={"weights": committed.name, "runs": runs})

    curves = curves or REPO_ROOT / "docs" / "media" / f"{target.stem}_curves.png"
    return chain_run(cfg, datasets, target, run_dir, command, "pretrain", init_path, chain, register, curves,
                     "generic pose detector", val, None, log, resume)
