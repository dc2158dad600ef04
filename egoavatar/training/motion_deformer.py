"""MotionDeformer training on a studio train_nohmd dataset -> checkpoint -> ONNX in the avatar bundle.

Supervision per frame τ (paper §4.3 / supp., DDC's recipe with our ground truth):
  L_vertex  mean ‖M_i − G_i‖ (cm) to the ground-truth surface registered on the template (meshes.npz
            ``template_vertices``: the studio knows the correspondence, so the per-vertex loss is exact);
  L_chamfer symmetric Chamfer (cm) between sampled predicted vertices and the full-resolution
            ground-truth body vertices (the paper's multi-view-stereo Chamfer term);
  L_sil     multi-view silhouette MSE of our soft rasteriser (``egoavatar.silhouette``) vs the masks;
regularisers:
  L_graph   embedded-deformation consistency Σ_(j,k)∈E ‖R_j(g_k − g_j) + g_j + t_j − (g_k + t_k)‖² (cm²):
            neighbouring nodes must agree where they overlap, keeping α, t smooth and locally rigid;
  L_lap     ‖d_i − mean_{j∈1-ring} d_j‖² (cm²): offsets carry folds, not noise;
  L_offset  ‖d_i‖² (cm²): the graph explains what it can, DeltaNet only the residual.
As DDC trains EGNet before DeltaNet, the first ``eg_only_fraction`` of the steps keep d = 0. At test
time θ comes from the IKSolver, noisier than motion capture: half the training windows get per-frame
noise on the network's input (not on the skinning θ or the targets), so that jitter is not read as motion.
The last ``val_fraction`` of the sequence (contiguous, unseen motion) is the validation split.
A run directory holds ``checkpoint.pt`` (resume), ``log.jsonl`` and ``loss.png``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from egoavatar.bundle import register_component
from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.dataset import StudioDataset
from egoavatar.errors import ArtifactError, InvalidInputError
from egoavatar.motion_deformer import (
    MotionDeformerConfig,
    MotionDeformerNet,
    export_onnx,
    motion_features,
    motion_windows,
)
from egoavatar.silhouette import RenderCameras, SoftRasterSettings, render_silhouettes, silhouette_loss
from egoavatar.training.curves import Panel, plot_panels

Log = Callable[[str], None]
CHECKPOINT = "checkpoint.pt"


@dataclass
class LossWeights:
    vertex: float = 1.0
    chamfer: float = 0.2
    silhouette: float = 100.0
    graph: float = 0.5
    laplacian: float = 1.0
    offset: float = 0.05


@dataclass
class TrainConfig:
    recipe: str = "default"
    steps: int = 20000
    batch: int = 8
    views_per_frame: int = 1  # silhouette views rendered per frame and step
    lr: float = 1e-3
    lr_final: float = 2e-5  # cosine decay to this
    weight_decay: float = 0.0
    eg_only_fraction: float = 0.3
    val_fraction: float = 0.1
    eval_every: int = 1000
    checkpoint_every: int = 500
    chamfer_points: int = 512
    max_minutes: float = 55.0
    seed: int = 0
    threads: int = 2
    max_frames: int | None = None
    # robustness to the IK's θ at test time: the network's *input* windows get i.i.d. per-frame noise
    # (half the samples), while skinning and targets keep the clean θ; IK on noisy joints errs by
    # ~0.1-0.2 rad per DoF, its frame-to-frame jitter is ~3× that of the real motion
    noise_dof_rad: float = 0.05
    noise_root_rad: float = 0.03
    noise_root_m: float = 0.01
    noise_fraction: float = 0.5
    weights: LossWeights = field(default_factory=LossWeights)
    net: MotionDeformerConfig = field(default_factory=MotionDeformerConfig)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        w = LossWeights(**d.pop("weights", {}))
        n = MotionDeformerConfig.from_dict(d.pop("net", {}))
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__}, weights=w, net=n)


RECIPES = {
    "tiny": dict(steps=120, batch=4, views_per_frame=2, eval_every=40, checkpoint_every=40, max_minutes=5.0,
                 max_frames=120),
    "default": {},
}


def recipe(name: str, **overrides) -> TrainConfig:
    """A training recipe ("tiny": minutes, to prove the loop; "default": ≤ 60 CPU minutes)."""
    if name not in RECIPES:
        raise InvalidInputError(f"unknown recipe {name!r}; known: {', '.join(RECIPES)}")
    return TrainConfig(recipe=name, **{**RECIPES[name], **overrides})


# ----------------------------------------------------------------------------- data
@dataclass
class GeometryData:
    """One studio dataset in memory: motion windows, ground-truth surfaces, dome masks and cameras."""

    windows: Tensor  # [T, 3, 54]
    template_vertices: Tensor  # [T, V, 3] ground truth registered on the template
    body_vertices: Tensor  # [T, Vb, 3] full-resolution ground truth
    masks: Tensor  # [T, C, H, W] uint8 (0/255), dome views
    cameras: RenderCameras  # C dome views

    def __len__(self) -> int:
        return int(self.windows.shape[0])


def load_geometry_data(dataset: Path, max_frames: int | None = None, masks: bool = True) -> GeometryData:
    """Read motion, meshes and the dome views' masks of a studio dataset."""
    data = StudioDataset(dataset)
    theta = data.motion()["theta"].astype(np.float32)
    meshes = data.meshes()
    T = len(theta) if max_frames is None else min(len(theta), max_frames)
    cams = data.dome_cameras
    if masks and not cams:
        raise InvalidInputError(f"{dataset} has no studio views for the silhouette loss")
    m = np.zeros((T, len(cams), cams[0].height if cams else 0, cams[0].width if cams else 0), np.uint8)
    if masks:
        for i in range(T):
            for c, cam in enumerate(cams):
                m[i, c] = data.mask(cam.name, i)
    return GeometryData(
        windows=motion_windows(torch.from_numpy(theta))[:T],
        template_vertices=torch.from_numpy(meshes["template_vertices"][:T].astype(np.float32)),
        body_vertices=torch.from_numpy(meshes["body_vertices"][:T].astype(np.float32)),
        masks=torch.from_numpy(m),
        cameras=RenderCameras.from_cameras(cams) if cams else None,  # type: ignore[arg-type]
    )


def feature_statistics(windows: Tensor) -> tuple[Tensor, Tensor]:  # [3, 54] windows -> mean, std [NUM_FEATURES]
    """Per-feature mean and standard deviation over the training windows (std floored at 0.05)."""
    with torch.no_grad():
        f = motion_features(windows)
    return f.mean(0), f.std(0).clamp_min(0.05)


# ----------------------------------------------------------------------------- losses
def chamfer_cm(
    a: Tensor,  # [B, P, 3]
    b: Tensor,  # [B, Q, 3]
) -> Tensor:  # []
    """Symmetric Chamfer distance (mean of nearest-neighbour distances both ways), in cm."""
    # nearest neighbours without autograd (one matmul), then distances of the matched pairs only
    with torch.no_grad():
        d2 = a.square().sum(-1)[:, :, None] + b.square().sum(-1)[:, None, :] - 2.0 * a @ b.transpose(1, 2)
        ab, ba = d2.argmin(dim=2), d2.argmin(dim=1)  # [B, P], [B, Q]
    to_b = (a - torch.gather(b, 1, ab[..., None].expand(-1, -1, 3))).norm(dim=-1)
    to_a = (b - torch.gather(a, 1, ba[..., None].expand(-1, -1, 3))).norm(dim=-1)
    return 50.0 * (to_b.mean() + to_a.mean())


def graph_consistency_cm2(
    char: Character,
    rotations: Tensor,  # [B, N, 3, 3]
    translations: Tensor,  # [B, N, 3]
) -> Tensor:  # []
    """Mean over graph edges (both directions) of ‖R_j(g_k − g_j) + g_j + t_j − (g_k + t_k)‖², cm²."""
    g = char.graph_nodes.to(rotations)
    e = char.graph_edges
    total = 0.0
    for j, k in ((e[:, 0], e[:, 1]), (e[:, 1], e[:, 0])):
        pred = (rotations[:, j] @ (g[k] - g[j]).unsqueeze(-1)).squeeze(-1) + g[j] + translations[:, j]
        total = total + (pred - g[k] - translations[:, k]).square().sum(-1).mean()
    return 0.5 * total * 1e4


def offset_laplacian_cm2(net: MotionDeformerNet, offsets: Tensor) -> Tensor:  # [B, V, 3] -> []
    """Mean squared 1-ring Laplacian of the offsets, cm²."""
    return (offsets - net.aggregate("vert_nb", offsets)).square().sum(-1).mean() * 1e4


def perturb_windows(
    windows: Tensor,  # [B, 3, 54]
    cfg: TrainConfig,
    gen: torch.Generator,
) -> Tensor:  # [B, 3, 54]
    """Input augmentation: i.i.d. per-frame noise on a random ``noise_fraction`` of the windows."""
    B = windows.shape[0]
    scale = torch.zeros(S.NUM_DOF)
    scale[0:3], scale[3:6], scale[6:] = cfg.noise_root_m, cfg.noise_root_rad, cfg.noise_dof_rad
    on = (torch.rand(B, generator=gen) < cfg.noise_fraction).float()[:, None, None]
    return windows + on * scale * torch.randn(windows.shape, generator=gen)


def geometry_losses(
    net: MotionDeformerNet,
    data: GeometryData,
    idx: Tensor,  # [B] frames
    views: Tensor | None,  # [B, k] dome views for the silhouette loss, or None
    w: LossWeights,
    gen: torch.Generator,
    chamfer_points: int,
    use_offsets: bool = True,
    inputs: Tensor | None = None,  # [B, 3, 54] the network's (perturbed) input windows; default clean
) -> tuple[Tensor, dict[str, float]]:
    """The weighted training loss of one batch and its parts (skinning always uses the clean θ)."""
    R, t, h = net.graph_deformation(data.windows[idx] if inputs is None else inputs)
    canonical = net.char.deform(R, t)
    d = net.vertex_offsets(h, canonical) if use_offsets else torch.zeros_like(canonical)
    verts = net.char.skin(canonical + d, net.char.forward_kinematics(data.windows[idx, -1]))
    gt = data.template_vertices[idx]
    parts: dict[str, Tensor] = {"vertex": (verts - gt).norm(dim=-1).mean() * 100.0}
    if w.chamfer > 0:
        V = verts.shape[1]
        pi = torch.randint(0, V, (chamfer_points,), generator=gen)
        qi = torch.randint(0, data.body_vertices.shape[1], (chamfer_points,), generator=gen)
        parts["chamfer"] = chamfer_cm(verts[:, pi], data.body_vertices[idx][:, qi])
    if w.silhouette > 0 and views is not None:
        k = views.shape[1]
        cams = data.cameras.select(views.reshape(-1))
        sil = render_silhouettes(verts.repeat_interleave(k, dim=0), net.char.template.faces, cams,
                                 SoftRasterSettings())
        target = data.masks[idx[:, None], views].reshape(sil.shape).float() / 255.0
        parts["silhouette"] = silhouette_loss(sil, target)
    if w.graph > 0:
        parts["graph"] = graph_consistency_cm2(net.char, R, t)
    if use_offsets:
        parts["laplacian"] = offset_laplacian_cm2(net, d)
        parts["offset"] = d.square().sum(-1).mean() * 1e4
    loss = sum(getattr(w, k) * v for k, v in parts.items())
    out = {k: float(v.detach()) for k, v in parts.items()}
    out["loss"] = float(loss.detach())
    return loss, out


# ----------------------------------------------------------------------------- training
def progress(cfg: TrainConfig, step: int, seconds: float) -> float:
    """Fraction of the run done: steps or the time budget, whichever runs out first (schedules follow it)."""
    budget = cfg.max_minutes * 60 if cfg.max_minutes else math.inf
    return max(step / max(1, cfg.steps), seconds / budget)


def _lr(cfg: TrainConfig, step: int, p: float) -> float:
    warm = min(1.0, (step + 1) / max(1, min(50, cfg.steps // 10)))
    c = 0.5 * (1 + math.cos(math.pi * min(1.0, p)))
    return warm * (cfg.lr_final + (cfg.lr - cfg.lr_final) * c)


def split(n: int, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Contiguous split: the last ``val_fraction`` of the frames validate."""
    nv = round(n * val_fraction) if n >= 10 else 0
    return np.arange(n - nv), np.arange(n - nv, n)


@torch.no_grad()
def evaluate_vertices(net: MotionDeformerNet, data: GeometryData, frames: np.ndarray, batch: int = 32) -> dict:
    """Mean per-vertex error (cm) of the network and of plain LBS on ``frames``."""
    net.eval()
    err, lbs = [], []
    for i in range(0, len(frames), batch):
        idx = torch.as_tensor(frames[i:i + batch])
        v = net(data.windows[idx])[0]
        gt = data.template_vertices[idx]
        err.append((v - gt).norm(dim=-1).mean(dim=1))
        lbs.append((net.char.pose(data.windows[idx, -1]) - gt).norm(dim=-1).mean(dim=1))
    net.train()
    if not err:
        return {"vertex_cm": float("nan"), "lbs_vertex_cm": float("nan")}
    return {"vertex_cm": float(torch.cat(err).mean() * 100), "lbs_vertex_cm": float(torch.cat(lbs).mean() * 100)}


def build_net(char: Character, cfg: TrainConfig, data: GeometryData, train_idx: np.ndarray) -> MotionDeformerNet:
    torch.manual_seed(cfg.seed)
    mean, std = feature_statistics(data.windows[torch.as_tensor(train_idx)])
    return MotionDeformerNet(char, cfg.net, mean, std)


def train(cfg: TrainConfig, dataset: Path, out_dir: Path, char: Character, resume: bool = True,
          log: Log = print) -> Path:
    """Train (or resume) into ``out_dir``; returns the checkpoint path."""
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg, Path(dataset), Path(out_dir), char, resume, log)
    finally:
        torch.set_num_threads(threads)


def _train(cfg: TrainConfig, dataset: Path, out_dir: Path, char: Character, resume: bool, log: Log) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    t_load = time.perf_counter()
    data = load_geometry_data(dataset, cfg.max_frames, masks=cfg.weights.silhouette > 0)
    train_idx, val_idx = split(len(data), cfg.val_fraction)
    log(f"{dataset}: {len(train_idx)} train / {len(val_idx)} val frames, {data.masks.shape[1]} views "
        f"({time.perf_counter() - t_load:.0f} s to load)")
    net = build_net(char, cfg, data, train_idx)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    state = {"step": 0, "seconds": 0.0, "history": [], "dataset": str(dataset)}
    ck_path = out_dir / CHECKPOINT
    if resume and ck_path.is_file():
        ck = torch.load(ck_path, map_location="cpu", weights_only=False)
        if ck["config"]["net"] != asdict(cfg.net):
            raise ArtifactError(f"{ck_path} was trained with another network config; use a new run directory")
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        state = ck["state"]
        log(f"resumed {ck_path} at step {state['step']} ({state['seconds'] / 60:.1f} min)")

    def save() -> None:
        tmp = ck_path.with_suffix(".tmp")
        torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "state": state,
                    "config": asdict(cfg), "subject": char.subject, "net_config": asdict(cfg.net)}, tmp)
        tmp.replace(ck_path)
        plot_losses(state["history"], out_dir / "loss.png", f"MotionDeformer {char.subject} ({cfg.recipe})")

    sums: dict[str, float] = {}
    n = 0
    C = data.masks.shape[1]
    while progress(cfg, state["step"], state["seconds"]) < 1.0:
        t0 = time.perf_counter()
        step = state["step"]
        p = progress(cfg, step, state["seconds"])
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)  # per-step seed: resumable exactly
        idx = torch.as_tensor(train_idx)[torch.randint(0, len(train_idx), (cfg.batch,), generator=gen)]
        views = None
        if C and cfg.weights.silhouette > 0:
            k = min(cfg.views_per_frame, C)
            views = torch.argsort(torch.rand(cfg.batch, C, generator=gen), dim=1)[:, :k]
        for g in opt.param_groups:
            g["lr"] = _lr(cfg, step, p)
        inputs = perturb_windows(data.windows[idx], cfg, gen) if cfg.noise_fraction > 0 else None
        loss, parts = geometry_losses(net, data, idx, views, cfg.weights, gen, cfg.chamfer_points,
                                      use_offsets=p >= cfg.eg_only_fraction, inputs=inputs)  # DDC: EGNet first
        if not math.isfinite(parts["loss"]):
            raise InvalidInputError(f"training diverged at step {step} (loss {parts['loss']})")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        for key, v in parts.items():
            sums[key] = sums.get(key, 0.0) + v
        n += 1
        state["step"] += 1
        state["seconds"] += time.perf_counter() - t0
        done = progress(cfg, state["step"], state["seconds"]) >= 1.0
        if state["step"] % cfg.eval_every == 0 or done:
            val = evaluate_vertices(net, data, val_idx)
            row = {"step": state["step"], "minutes": state["seconds"] / 60, "lr": opt.param_groups[0]["lr"],
                   "train": {k: v / max(n, 1) for k, v in sums.items()}, "val": val}
            state["history"].append(row)
            with open(out_dir / "log.jsonl", "a") as fh:
                fh.write(json.dumps(row) + "\n")
            log(f"step {state['step']}/{cfg.steps} ({state['seconds'] / 60:.1f} min): "
                + ", ".join(f"{k} {v:.4g}" for k, v in row["train"].items())
                + f" | val vertex {val['vertex_cm']:.3f} cm (LBS {val['lbs_vertex_cm']:.3f} cm)")
            sums, n = {}, 0
        if state["step"] % cfg.checkpoint_every == 0 or done:
            save()
    if state["step"] < cfg.steps:
        log(f"stopped by the {cfg.max_minutes} min budget at step {state['step']}/{cfg.steps}")
    if not ck_path.is_file():
        save()
    return ck_path


def load_net(checkpoint: Path, char: Character) -> MotionDeformerNet:
    """A trained network from a checkpoint."""
    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise ArtifactError(f"MotionDeformer checkpoint {checkpoint} does not exist")
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if ck.get("subject") != char.subject:
        raise ArtifactError(f"{checkpoint} was trained for subject {ck.get('subject')!r}, not {char.subject!r}")
    net = MotionDeformerNet(char, MotionDeformerConfig.from_dict(ck["net_config"]))
    net.load_state_dict(ck["model"])
    net.eval()
    return net


def export_to_bundle(checkpoint: Path, bundle_dir: Path, char: Character, command: str) -> Path:
    """Checkpoint -> ``motion_deformer.onnx`` in the bundle, registered as component ``motion_deformer``."""
    net = load_net(checkpoint, char)
    path = export_onnx(net, Path(bundle_dir) / "motion_deformer.onnx")
    register_component(Path(bundle_dir), "motion_deformer", "motion_deformer.onnx", command, char.subject)
    return path


# ----------------------------------------------------------------------------- curves
def plot_losses(history: list[dict], path: Path, title: str = "") -> None:
    """Training loss parts (log scale) and validation vertex error vs step, as a PNG."""
    keys = sorted({k for r in history for k in r["train"]})
    steps = [r["step"] for r in history]
    plot_panels(path, [
        Panel("train losses (log)", steps, [(k, [r["train"].get(k, np.nan) for r in history]) for k in keys], True),
        Panel("val vertex error cm", steps, [("net", [r["val"]["vertex_cm"] for r in history]),
                                             ("LBS", [r["val"]["lbs_vertex_cm"] for r in history])]),
    ], title)
