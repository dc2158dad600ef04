"""Training the GaussianPredictor on a studio dataset's multi-view images (L1 + SSIM; ID-MRF pluggable).

The paper's training scheme: all Gaussians are trained on ``train_nohmd``; the body Gaussians are then
fine-tuned on ``train_hmd`` (``TrainConfig.init`` + ``body_only``), where the headset hides the face. There
the head and headset pixels are left out of the image loss, and the head texels' raw outputs are held
to the ``train_nohmd`` model's (an L1 anchor, ``w_head_anchor``), so that one network carries the
``train_nohmd`` head and the fine-tuned body: the assembly happens in training, and inference runs a
single UNet instead of two (deliberate: a second UNet would double the predictor's per-frame cost).

ID-MRF needs pretrained VGG features, which cannot be downloaded here: ``--idmrf-weights PATH``
loads a user-supplied torchvision VGG19 state dict (``egoavatar.perceptual``); without it the term is
off and the run's metadata says so. Its weight ``w_idmrf`` (0.02 against L1 1, SSIM 0.2) is a starting
point we could not tune without the weights.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from kornia.losses import ssim_loss

from egoavatar.bundle import AvatarBundle
from egoavatar.cameras import Camera
from egoavatar.character import skeleton as S
from egoavatar.dataset import StudioDataset
from egoavatar.errors import InvalidInputError, NotFoundError
from egoavatar.gaussian_predictor import (
    GaussianConfig,
    GaussianPredictorNet,
    TexelTable,
    assemble,
    normal_map,
    render_gaussians,
    texel_geometry,
)
from egoavatar.headset import LABEL_HEADSET
from egoavatar.perceptual import IDMRFLoss, VGG19Features
from egoavatar.training.curves import Panel, plot_panels
from egoavatar.training.schedule import warmup_cosine


@dataclass
class TrainConfig:
    minutes: float = 20.0
    max_steps: int = 100_000
    views_per_step: int = 3
    lr: float = 1e-3  # the UNet (the paper: 3e-4 for a GPU-sized run)
    lr_base: float = 1.5e-2  # the per-texel base map (few views see a texel per step: a high rate)
    lr_final_fraction: float = 0.1  # cosine decay to this fraction over max(step / max_steps, time / minutes)
    w_l1: float = 1.0
    w_ssim: float = 0.2
    seed: int = 0
    checkpoint_every: int = 100
    eval_every: int = 100
    val_fraction: float = 0.1  # the last frames of the sequence (unseen motion), contiguous
    val_pairs: int = 6  # fixed (frame, view) pairs evaluated every ``eval_every`` steps
    idmrf_weights: str | None = None
    w_idmrf: float = 0.02
    init: str | None = None  # warm start: a checkpoint.pt whose weights (and GaussianConfig) this run starts from
    body_only: bool = False  # fine-tune the body: head/headset pixels out of the loss, head texels anchored to init
    w_head_anchor: float = 1.0


class ViewDataset:
    """Frames of a studio dataset with their dome images, masks and registered GT template meshes."""

    def __init__(self, root: Path):
        self.studio = StudioDataset(root)
        self.root = self.studio.root
        self.cameras = self.studio.dome_cameras
        if not self.cameras:
            raise InvalidInputError(f"{root} has no studio views (capture with --views N)")
        self.vertices = self.studio.meshes()["template_vertices"]
        self.theta = self.studio.motion()["theta"]

    def __len__(self) -> int:
        return len(self.vertices)

    def image(self, cam: Camera, frame: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (rgb [H, W, 3] in [0, 1] on black, body mask [H, W], head mask [H, W])."""
        img = self.studio.image(cam.name, frame).astype(np.float32) / 255
        mask = self.studio.mask(cam.name, frame) > 127
        labels = self.studio.labels(cam.name, frame)
        head = (labels == 1 + S.PARTS.index("head")) | (labels == LABEL_HEADSET)
        return torch.from_numpy(img * mask[..., None]), torch.from_numpy(mask), torch.from_numpy(head)


def plot_curve(path: Path, history: list[dict], title: str = "") -> None:
    """Train loss (log) and validation PSNR vs step, as a PNG next to the checkpoint."""
    steps = [r["step"] for r in history]
    plot_panels(path, [Panel("loss (log)", steps, [("train", [r["train"] for r in history]),
                                                   ("val", [r["val_loss"] for r in history])], True),
                       Panel("val PSNR dB", steps, [("val", [r["val_psnr"] for r in history])])], title)


def frame_gaussians(net: GaussianPredictorNet, data: ViewDataset, f: int, table: TexelTable, faces: torch.Tensor,
                    root_rest: np.ndarray, gcfg: GaussianConfig, teacher: GaussianPredictorNet | None = None
                    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """One training frame's Gaussians (ground-truth template mesh, the UNet's root input as at inference)
    and the head anchor: mean |raw − teacher's raw| over the head texels (0 without a teacher)."""
    v = torch.from_numpy(data.vertices[f : f + 1])
    pos, n, q = texel_geometry(v, faces, table)
    root = torch.from_numpy((data.theta[f : f + 1, :3] + root_rest).astype(np.float32))
    nmap = normal_map(n, table)
    raw = net(nmap, root)
    anchor = raw.new_zeros(())
    if teacher is not None:
        with torch.no_grad():
            ref = teacher(nmap, root)
        R = table.resolution
        idx = (table.rows * R + table.cols)[table.is_head]
        anchor = (raw.flatten(2)[:, :, idx] - ref.flatten(2)[:, :, idx]).abs().mean()
    return {k: x[0] for k, x in assemble(raw, table, pos, q, gcfg).items()}, anchor


def view_loss(g: dict[str, torch.Tensor], cam: Camera, target: torch.Tensor, tcfg: TrainConfig,
              exclude: torch.Tensor | None = None, idmrf: IDMRFLoss | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (weighted L1 + SSIM (+ ID-MRF) loss, mse) of one rendered view against its target image [H, W, 3];
    ``exclude`` [H, W] bool: pixels left out (both images black there)."""
    rgb, _ = render_gaussians(g, cam)
    if exclude is not None:
        keep = (~exclude).to(rgb.dtype)[..., None]
        rgb, target = rgb * keep, target * keep
    l1 = (rgb - target).abs().mean()
    ss = ssim_loss(rgb.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], window_size=7)
    loss = tcfg.w_l1 * l1 + tcfg.w_ssim * ss
    if idmrf is not None:
        loss = loss + tcfg.w_idmrf * idmrf(rgb, target)
    return loss, (rgb - target).square().mean()


def train(avatar: str, dataset: Path, out: Path, gcfg: GaussianConfig, tcfg: TrainConfig, progress=None) -> dict:
    """Train (or resume) in ``out``: checkpoint.pt, loss.png, train.json; stops at max_steps or the time budget."""
    import math

    torch.manual_seed(tcfg.seed)
    torch.set_num_threads(2)
    char = AvatarBundle.open(avatar).character()
    data = ViewDataset(dataset)
    table = TexelTable.build(char, gcfg.uv_resolution)
    faces = char.template.faces
    root_rest = char.joint_centers[0].numpy()
    net = GaussianPredictorNet(gcfg)
    teacher = None
    if tcfg.init:
        init = load_net(Path(tcfg.init))
        if init.cfg != gcfg:
            raise InvalidInputError(f"--init {tcfg.init} was trained with {asdict(init.cfg)}, not {asdict(gcfg)}")
        net.load_state_dict(init.state_dict())
        if tcfg.body_only:  # batch statistics as the student's, running statistics frozen (momentum 0)
            teacher = init.requires_grad_(False).train()
            for m in teacher.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.momentum = 0.0
    elif tcfg.body_only:
        raise InvalidInputError("body_only fine-tuning needs init (the train_nohmd checkpoint whose head it keeps)")
    groups = [{"params": list(net.unet.parameters()), "lr": tcfg.lr, "base_lr": tcfg.lr}]
    if net.base is not None:
        groups.append({"params": [net.base], "lr": tcfg.lr_base, "base_lr": tcfg.lr_base})
    opt = torch.optim.Adam(groups)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"
    n_val = max(1, int(len(data) * tcfg.val_fraction))
    n_train = len(data) - n_val
    vrng = np.random.default_rng(tcfg.seed + 1)
    val_pairs = [(int(n_train + vrng.integers(n_val)), int(vrng.integers(len(data.cameras))))
                 for _ in range(tcfg.val_pairs)]
    history: list[dict] = []
    losses: list[float] = []
    step, spent = 0, 0.0
    if ckpt.is_file():  # resume
        state = torch.load(ckpt, weights_only=False)
        if GaussianConfig.from_dict(state.get("gcfg", {})) != gcfg:  # fields added later take their defaults
            raise InvalidInputError(f"{ckpt} was trained with {state.get('gcfg')}, not {asdict(gcfg)}: use another --out")
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        for gr, lr in zip(opt.param_groups, [tcfg.lr, tcfg.lr_base], strict=False):  # this run's rates
            gr["base_lr"] = lr
        losses, history, step, spent = state["losses"], state.get("history", []), state["step"], state.get("seconds", 0.0)
    idmrf = IDMRFLoss(VGG19Features.from_file(tcfg.idmrf_weights)) if tcfg.idmrf_weights else None

    def save() -> None:
        torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "losses": losses, "history": history,
                    "step": step, "seconds": spent, "gcfg": asdict(gcfg), "train": asdict(tcfg)}, ckpt)
        plot_curve(out / "loss.png", history, f"GaussianPredictor {char.subject} uv{gcfg.uv_resolution}")

    def validate() -> dict:
        net.eval()
        with torch.no_grad():
            ls, ps = [], []
            for f, ci in val_pairs:
                cam = data.cameras[ci]
                target, _, head = data.image(cam, f)
                g, _ = frame_gaussians(net, data, f, table, faces, root_rest, gcfg)
                loss, mse = view_loss(g, cam, target, tcfg, head if tcfg.body_only else None)
                ls.append(float(loss))
                ps.append(10 * math.log10(1.0 / max(float(mse), 1e-10)))
        net.train()
        return {"step": step, "train": float(np.mean(losses[-tcfg.eval_every:])) if losses else float("nan"),
                "val_loss": float(np.mean(ls)), "val_psnr": float(np.mean(ps)), "seconds": spent}

    budget = tcfg.minutes * 60
    t_start = time.perf_counter() - spent
    net.train()
    while step < tcfg.max_steps:
        spent = time.perf_counter() - t_start
        if spent >= budget:
            break
        rng = np.random.default_rng([tcfg.seed, step])  # deterministic per step, also across resumes
        p = max(step / tcfg.max_steps, spent / budget)
        for gr in opt.param_groups:
            gr["lr"] = warmup_cosine(gr["base_lr"], step, 0, p, tcfg.lr_final_fraction)
        f = int(rng.integers(n_train))
        g, anchor = frame_gaussians(net, data, f, table, faces, root_rest, gcfg, teacher)
        k = min(tcfg.views_per_step, len(data.cameras))
        loss = tcfg.w_head_anchor * anchor
        for ci in rng.choice(len(data.cameras), size=k, replace=False):
            target, _, head = data.image(data.cameras[int(ci)], f)
            loss = loss + view_loss(g, data.cameras[int(ci)], target, tcfg, head if tcfg.body_only else None,
                                    idmrf)[0] / k
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        step += 1
        if progress:
            progress(step, losses[-1])
        if step % tcfg.eval_every == 0:
            history.append(validate())
        if step % tcfg.checkpoint_every == 0:
            save()
    spent = time.perf_counter() - t_start
    if not history or history[-1]["step"] != step:
        history.append(validate())
    save()
    idmrf_note = (f"on: VGG19 {tcfg.idmrf_weights}, weight {tcfg.w_idmrf}" if idmrf is not None
                  else "off (no VGG19 weights given: --idmrf-weights)")
    meta = {"steps": step, "final_loss": float(np.mean(losses[-20:])) if losses else None,
            "val_psnr": history[-1]["val_psnr"], "seconds": spent, "dataset": str(dataset), "config": asdict(gcfg),
            "train": asdict(tcfg), "idmrf": idmrf_note,
            "val_psnr_region": "body, head and headset excluded" if tcfg.body_only else "whole image"}
    (out / "train.json").write_text(json.dumps(meta, indent=1))
    return meta


def checkpoint_config(checkpoint: Path) -> GaussianConfig:
    """The GaussianConfig a checkpoint was trained with."""
    if not Path(checkpoint).is_file():
        raise NotFoundError(f"no checkpoint at {checkpoint}")
    return GaussianConfig.from_dict(torch.load(checkpoint, weights_only=False).get("gcfg", {}))


def load_net(checkpoint: Path) -> GaussianPredictorNet:
    if not Path(checkpoint).is_file():
        raise NotFoundError(f"no checkpoint at {checkpoint}")
    state = torch.load(checkpoint, weights_only=False)
    net = GaussianPredictorNet(GaussianConfig.from_dict(state["gcfg"]))
    net.load_state_dict(state["net"])
    return net.eval()
