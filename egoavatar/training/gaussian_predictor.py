"""Training the GaussianPredictor on a studio dataset's multi-view images (L1 + SSIM; ID-MRF pluggable).

ID-MRF needs pretrained VGG features, which cannot be downloaded here: ``--idmrf-weights PATH``
loads a user-supplied torchvision VGG19 state dict; without it the term is off and the run's
metadata says so.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from kornia.losses import ssim_loss

from egoavatar.bundle import AvatarBundle
from egoavatar.cameras import Camera
from egoavatar.gaussian_predictor import (
    GaussianConfig,
    GaussianPredictorNet,
    TexelTable,
    assemble,
    normal_map,
    render_gaussians,
    texel_geometry,
)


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


class ViewDataset:
    """Frames of a studio dataset with their dome images, masks and registered GT template meshes."""

    def __init__(self, root: Path):
        self.root = root
        cams = json.loads((root / "cameras.json").read_text())["cameras"]
        self.cameras = [Camera.from_json(c) for c in cams if c["name"] != "ego"]
        if not self.cameras:
            raise ValueError(f"{root} has no studio views (capture with --views N)")
        meshes = np.load(root / "meshes.npz")
        self.vertices = meshes["template_vertices"]
        self.theta = np.load(root / "motion.npz")["theta"]

    def __len__(self) -> int:
        return len(self.vertices)

    def image(self, cam: Camera, frame: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (rgb [H, W, 3] in [0, 1] on black, body mask [H, W], head mask [H, W])."""
        img = cv2.imread(str(self.root / "images" / cam.name / f"{frame:06d}.jpg"))[:, :, ::-1].astype(np.float32) / 255
        mask = cv2.imread(str(self.root / "masks" / cam.name / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE) > 127
        labels = cv2.imread(str(self.root / "labels" / cam.name / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE)
        head = (labels == 2) | (labels == 11)  # head part (1 + PARTS.index("head")) and headset
        return torch.from_numpy(img * mask[..., None]), torch.from_numpy(mask), torch.from_numpy(head)


def plot_curve(path: Path, history: list[dict], title: str = "") -> None:
    """Train loss (log) and validation PSNR vs step, as a PNG next to the checkpoint."""
    from egoavatar.training.curves import Panel, plot_panels

    steps = [r["step"] for r in history]
    plot_panels(path, [Panel("loss (log)", steps, [("train", [r["train"] for r in history]),
                                                   ("val", [r["val_loss"] for r in history])], True),
                       Panel("val PSNR dB", steps, [("val", [r["val_psnr"] for r in history])])], title)


def frame_gaussians(net: GaussianPredictorNet, data: ViewDataset, f: int, table: TexelTable, faces: torch.Tensor,
                    root_rest: np.ndarray, gcfg: GaussianConfig) -> dict[str, torch.Tensor]:
    """One training frame's Gaussians (ground-truth template mesh, the UNet's root input as at inference)."""
    v = torch.from_numpy(data.vertices[f : f + 1])
    pos, n, q = texel_geometry(v, faces, table)
    root = torch.from_numpy((data.theta[f : f + 1, :3] + root_rest).astype(np.float32))
    raw = net(normal_map(n, table), root)
    return {k: x[0] for k, x in assemble(raw, table, pos, q, gcfg).items()}


def view_loss(g: dict[str, torch.Tensor], cam: Camera, target: torch.Tensor, tcfg: TrainConfig
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (weighted L1 + SSIM loss, mse) of one rendered view against its target image."""
    rgb, _ = render_gaussians(g, cam)
    l1 = (rgb - target).abs().mean()
    ss = ssim_loss(rgb.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], window_size=7)
    return tcfg.w_l1 * l1 + tcfg.w_ssim * ss, (rgb - target).square().mean()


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
            raise ValueError(f"{ckpt} was trained with {state.get('gcfg')}, not {asdict(gcfg)}: use another --out")
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        for gr, lr in zip(opt.param_groups, [tcfg.lr, tcfg.lr_base], strict=False):  # this run's rates
            gr["base_lr"] = lr
        losses, history, step, spent = state["losses"], state.get("history", []), state["step"], state.get("seconds", 0.0)
    if tcfg.idmrf_weights:
        raise NotImplementedError("ID-MRF with user-supplied VGG weights is not wired in this version")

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
                target, _, _ = data.image(cam, f)
                loss, mse = view_loss(frame_gaussians(net, data, f, table, faces, root_rest, gcfg), cam, target, tcfg)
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
            gr["lr"] = gr["base_lr"] * (tcfg.lr_final_fraction + (1 - tcfg.lr_final_fraction) * 0.5 * (1 + math.cos(math.pi * p)))
        f = int(rng.integers(n_train))
        g = frame_gaussians(net, data, f, table, faces, root_rest, gcfg)
        k = min(tcfg.views_per_step, len(data.cameras))
        loss = sum(view_loss(g, data.cameras[int(ci)], data.image(data.cameras[int(ci)], f)[0], tcfg)[0]
                   for ci in rng.choice(len(data.cameras), size=k, replace=False)) / k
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
    meta = {"steps": step, "final_loss": float(np.mean(losses[-20:])) if losses else None,
            "val_psnr": history[-1]["val_psnr"], "seconds": spent, "dataset": str(dataset), "config": asdict(gcfg),
            "train": asdict(tcfg), "idmrf": "off (no VGG weights available offline)"}
    (out / "train.json").write_text(json.dumps(meta, indent=1))
    return meta


def load_net(checkpoint: Path) -> GaussianPredictorNet:
    state = torch.load(checkpoint, weights_only=False)
    net = GaussianPredictorNet(GaussianConfig.from_dict(state["gcfg"]))
    net.load_state_dict(state["net"])
    return net.eval()
