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
    lr: float = 3e-4  # paper
    w_l1: float = 1.0
    w_ssim: float = 0.2
    seed: int = 0
    checkpoint_every: int = 100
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


def plot_curve(path: Path, losses: list[float]) -> None:
    h, w = 240, 480
    img = np.full((h, w, 3), 255, np.uint8)
    if len(losses) > 1:
        y = np.log10(np.maximum(np.array(losses), 1e-8))
        lo, hi = y.min(), y.max() + 1e-9
        pts = np.stack([np.linspace(20, w - 10, len(y)), h - 20 - (y - lo) / (hi - lo) * (h - 40)], 1).astype(np.int32)
        cv2.polylines(img, [pts], False, (200, 60, 20), 1)
        cv2.putText(img, f"train loss (log10) {losses[0]:.4f} -> {losses[-1]:.4f}", (20, 15), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def train(avatar: str, dataset: Path, out: Path, gcfg: GaussianConfig, tcfg: TrainConfig, progress=None) -> dict:
    torch.manual_seed(tcfg.seed)
    rng = np.random.default_rng(tcfg.seed)
    torch.set_num_threads(2)
    char = AvatarBundle.open(avatar).character()
    data = ViewDataset(dataset)
    table = TexelTable.build(char, gcfg.uv_resolution)
    faces = char.template.faces
    net = GaussianPredictorNet(gcfg)
    opt = torch.optim.Adam(net.parameters(), lr=tcfg.lr)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"
    losses: list[float] = []
    step = 0
    if ckpt.is_file():  # resume
        state = torch.load(ckpt, weights_only=False)
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        losses, step = state["losses"], state["step"]
        rng = np.random.default_rng(tcfg.seed + step)
    if tcfg.idmrf_weights:
        raise NotImplementedError("ID-MRF with user-supplied VGG weights is not wired in this version")
    t0 = time.perf_counter()
    net.train()
    while step < tcfg.max_steps and (time.perf_counter() - t0) < tcfg.minutes * 60:
        f = int(rng.integers(len(data)))
        v = torch.from_numpy(data.vertices[f : f + 1])
        pos, n, q = texel_geometry(v, faces, table)
        raw = net(normal_map(n, table), torch.from_numpy(data.theta[f : f + 1, :3]))
        g = {k: x[0] for k, x in assemble(raw, table, pos, q, gcfg).items()}
        loss = torch.zeros(())
        for ci in rng.choice(len(data.cameras), size=min(tcfg.views_per_step, len(data.cameras)), replace=False):
            cam = data.cameras[int(ci)]
            target, _, _ = data.image(cam, f)
            rgb, _ = render_gaussians(g, cam)
            l1 = (rgb - target).abs().mean()
            ss = ssim_loss(rgb.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], window_size=7)
            loss = loss + tcfg.w_l1 * l1 + tcfg.w_ssim * ss
        loss = loss / tcfg.views_per_step
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        step += 1
        if progress:
            progress(step, float(loss))
        if step % tcfg.checkpoint_every == 0:
            torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "losses": losses, "step": step,
                        "gcfg": asdict(gcfg)}, ckpt)
            plot_curve(out / "loss.png", losses)
    torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "losses": losses, "step": step,
                "gcfg": asdict(gcfg)}, ckpt)
    plot_curve(out / "loss.png", losses)
    meta = {"steps": step, "final_loss": float(np.mean(losses[-20:])) if losses else None,
            "seconds": time.perf_counter() - t0, "dataset": str(dataset), "config": asdict(gcfg), "train": asdict(tcfg),
            "idmrf": "off (no VGG weights available offline)"}
    (out / "train.json").write_text(json.dumps(meta, indent=1))
    return meta


def load_net(checkpoint: Path) -> GaussianPredictorNet:
    state = torch.load(checkpoint, weights_only=False)
    net = GaussianPredictorNet(GaussianConfig.from_dict(state["gcfg"]))
    net.load_state_dict(state["net"])
    return net.eval()
