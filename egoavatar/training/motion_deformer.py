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

import cv2
import numpy as np
import torch
from torch import Tensor

from egoavatar.cameras import Camera
from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.errors import ArtifactError, InvalidInputError
from egoavatar.motion_deformer import (
    MotionDeformerConfig,
    MotionDeformerNet,
    motion_features,
    motion_windows,
)
from egoavatar.silhouette import RenderCameras, SoftRasterSettings, render_silhouettes, silhouette_loss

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
    preset: str = "default"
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


PRESETS = {
    "tiny": dict(steps=120, batch=4, views_per_frame=2, eval_every=40, checkpoint_every=40, max_minutes=5.0,
                 max_frames=120),
    "default": {},
}


def preset(name: str, **overrides) -> TrainConfig:
    """A named training configuration ("tiny": minutes, to prove the loop; "default": ≤ 60 CPU minutes)."""
    if name not in PRESETS:
        raise InvalidInputError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return TrainConfig(preset=name, **{**PRESETS[name], **overrides})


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


def dataset_frames(dataset: Path) -> int:
    meta = json.loads((Path(dataset) / "dataset.json").read_text())
    return int(meta["frames"])


def load_dome_cameras(dataset: Path) -> list[Camera]:
    cams = [Camera.from_json(c) for c in json.loads((Path(dataset) / "cameras.json").read_text())["cameras"]]
    return [c for c in cams if c.name != "ego"]


def load_geometry_data(dataset: Path, max_frames: int | None = None, masks: bool = True) -> GeometryData:
    """Read motion, meshes and the dome views' masks of a studio dataset."""
    dataset = Path(dataset)
    if not (dataset / "dataset.json").is_file():
        raise InvalidInputError(f"{dataset} is not a finished studio dataset (no dataset.json)")
    theta = np.load(dataset / "motion.npz")["theta"].astype(np.float32)
    meshes = np.load(dataset / "meshes.npz")
    T = len(theta) if max_frames is None else min(len(theta), max_frames)
    cams = load_dome_cameras(dataset)
    if masks and not cams:
        raise InvalidInputError(f"{dataset} has no studio views for the silhouette loss")
    m = np.zeros((T, len(cams), cams[0].height if cams else 0, cams[0].width if cams else 0), np.uint8)
    if masks:
        for i in range(T):
            for c, cam in enumerate(cams):
                img = cv2.imread(str(dataset / "masks" / cam.name / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    raise InvalidInputError(f"{dataset}: missing mask {cam.name}/{i:06d}.png")
                m[i, c] = img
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
        plot_losses(state["history"], out_dir / "loss.png", f"MotionDeformer {char.subject} ({cfg.preset})")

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
    from egoavatar.bundle import register_component
    from egoavatar.motion_deformer import export_onnx

    net = load_net(checkpoint, char)
    path = export_onnx(net, Path(bundle_dir) / "motion_deformer.onnx")
    register_component(Path(bundle_dir), "motion_deformer", "motion_deformer.onnx", command, char.subject)
    return path


# ----------------------------------------------------------------------------- curves
def plot_losses(history: list[dict], path: Path, title: str = "") -> None:
    """Training loss parts (log scale) and validation vertex error vs step, as a PNG."""
    from egoavatar.training.curves import Panel, plot_panels

    keys = sorted({k for r in history for k in r["train"]})
    steps = [r["step"] for r in history]
    plot_panels(path, [
        Panel("train losses (log)", steps, [(k, [r["train"].get(k, np.nan) for r in history]) for k in keys], True),
        Panel("val vertex error cm", steps, [("net", [r["val"]["vertex_cm"] for r in history]),
                                             ("LBS", [r["val"]["lbs_vertex_cm"] for r in history])]),
    ], title)


# ----------------------------------------------------------------------------- point-to-surface distance
def closest_point_on_triangles(
    p: np.ndarray,  # [P, 3]
    a: np.ndarray, b: np.ndarray, c: np.ndarray,  # [P, 3] triangle corners
) -> np.ndarray:  # [P, 3]
    """Closest point of each triangle to each point (Ericson, Real-Time Collision Detection §5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
    v, w = vb / denom, vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]  # interior
    eps = 1e-30
    # edges (checked before vertices, which override them)
    m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    t = (d4 - d3) / np.maximum((d4 - d3) + (d5 - d6), eps)
    out = np.where(m[:, None], b + (c - b) * t[:, None], out)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = d2 / np.maximum(d2 - d6, eps)
    out = np.where(m[:, None], a + ac * t[:, None], out)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = d1 / np.maximum(d1 - d3, eps)
    out = np.where(m[:, None], a + ab * t[:, None], out)
    out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)
    return out


class SurfaceDistance:
    """Point-to-surface distance to one triangle mesh topology (the ground-truth body), many frames."""

    def __init__(self, faces: np.ndarray, num_vertices: int, k: int = 12):
        self.faces = np.asarray(faces, dtype=np.int64)
        self.k = k
        inc: list[list[int]] = [[] for _ in range(num_vertices)]
        for f, tri in enumerate(self.faces):
            for v in tri:
                inc[int(v)].append(f)
        self.used = np.array([v for v, x in enumerate(inc) if x], dtype=np.int64)  # vertices on some face
        dmax = max(len(x) for x in inc)
        self.vertex_faces = np.full((len(self.used), dmax), -1, dtype=np.int64)
        for i, v in enumerate(self.used):
            self.vertex_faces[i, : len(inc[v])] = inc[v]

    def __call__(self, points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """points [P, 3], this frame's mesh vertices [Vb, 3] -> distances [P] (metres)."""
        # the closest point lies on a face around one of the k nearest mesh vertices (for the studio's
        # dense, regular meshes; tested against trimesh)
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=np.float64)
        verts = np.asarray(vertices, dtype=np.float64)
        _, nn = cKDTree(verts[self.used]).query(pts, k=self.k)
        cand = self.vertex_faces[nn].reshape(len(pts), -1)  # [P, k·dmax]
        best = np.full(len(pts), np.inf)
        for j in range(cand.shape[1]):
            f = cand[:, j]
            ok = f >= 0
            if not ok.any():
                continue
            tri = self.faces[f[ok]]
            q = closest_point_on_triangles(pts[ok], verts[tri[:, 0]], verts[tri[:, 1]], verts[tri[:, 2]])
            best[ok] = np.minimum(best[ok], np.linalg.norm(q - pts[ok], axis=1))
        return best


# ----------------------------------------------------------------------------- evaluation (egoavatar eval geometry)
IK_NOISE_M = 0.02  # ik-gt-noisy: Gaussian noise on the ground-truth joints (as egoavatar.cli.ik's evaluation)
IK_DROP = 0.10  # ... and this fraction of the joints missing


def theta_source(source: str, char: Character, motion: dict, seed: int = 0, avatar: str | Path | None = None,
                 dataset: Path | None = None) -> np.ndarray:
    """θ [T, 54] for an evaluation: "gt", "ik-gt-noisy" (IKSolver on perturbed GT joints), "detector"
    (detector + streaming IK on the dataset's ego frames) or a .npy file."""
    gt = np.asarray(motion["theta"], dtype=np.float32)
    if source == "gt":
        return gt
    if source == "ik-gt-noisy":
        from egoavatar.ik_solver import IKSolver

        solver = None
        if avatar is not None:
            try:
                from egoavatar.cli.ik import load_solver

                solver = load_solver(str(avatar))
            except Exception:  # no ik component in the bundle (yet): the solver's defaults
                solver = None
        solver = solver or IKSolver(char)
        joints = np.asarray(motion["joints_world"], dtype=np.float64)
        rng = np.random.default_rng(seed)
        noisy = joints + rng.normal(scale=IK_NOISE_M, size=joints.shape)
        conf = (rng.random(joints.shape[:2]) > IK_DROP).astype(np.float64)
        return solver.solve_batch(noisy, conf).theta.astype(np.float32)
    if source == "detector":  # the pipeline's motion: the bundle's EgoPoseDetector, then the streaming IKSolver
        from egoavatar.cli.ik import detector_theta

        if avatar is None or dataset is None:
            raise InvalidInputError("θ source 'detector' needs the avatar and the dataset")
        return detector_theta(str(avatar), Path(dataset)).astype(np.float32)
    path = Path(source)
    if path.suffix == ".npy" and path.is_file():
        th = np.load(path).astype(np.float32)
        if th.shape != gt.shape:
            raise InvalidInputError(f"{path}: θ must be {gt.shape}, got {th.shape}")
        return th
    raise InvalidInputError(f"unknown θ source {source!r}: gt, ik-gt-noisy, detector or an existing .npy file [T, 54]")


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts[1:] if len(ts) > 1 else ts))


def evaluate_geometry(avatar: str | Path, dataset: Path, json_out: Path | None = None, preset_name: str = "both",
                      theta: str = "gt", every: int = 4, quality_frames: int = 4, seed: int = 0,
                      log: Log = lambda m: None, mask: str = "detector") -> dict:
    """P2SD (cm, head excluded, to the full-resolution ground truth) and ego IoU of each geometry stage."""
    from egoavatar.bundle import AvatarBundle
    from egoavatar.ego_deformer import EgoDeformerSession, body_target, ego_camera_at
    from egoavatar.ego_deformer import preset as ego_preset
    from egoavatar.motion_deformer import MotionDeformer
    from egoavatar.silhouette import iou as mask_iou

    if preset_name not in ("realtime", "quality", "both"):
        raise InvalidInputError(f"preset must be realtime, quality or both, got {preset_name!r}")
    if every < 1:
        raise InvalidInputError("every must be ≥ 1")
    if mask not in ("detector", "gt"):
        raise InvalidInputError(f"mask must be 'detector' or 'gt', got {mask!r}")
    dataset = Path(dataset)
    if not (dataset / "dataset.json").is_file():
        raise InvalidInputError(f"{dataset} is not a finished studio dataset (no dataset.json)")
    bundle = AvatarBundle.open(avatar)
    char = bundle.character()
    md = MotionDeformer.from_bundle(bundle, threads=1)
    motion = dict(np.load(dataset / "motion.npz"))
    meshes = np.load(dataset / "meshes.npz")
    body_v = meshes["body_vertices"]
    main = char.meta.get("body_main_faces")
    body_f = meshes["body_faces"][: main or None]
    cams = [Camera.from_json(c) for c in json.loads((dataset / "cameras.json").read_text())["cameras"]]
    ego0 = next(c for c in cams if c.name == "ego")
    T = len(motion["theta"])
    frames = np.arange(0, T, every)
    keep = (char.template.parts != S.PARTS.index("head")).numpy()
    p2s = SurfaceDistance(body_f, body_v.shape[1])

    def p2sd_cm(verts: np.ndarray, idx: np.ndarray) -> float:
        return float(np.mean([p2s(verts[k][keep], body_v[t]).mean() for k, t in enumerate(idx)]) * 100)

    detected = None
    if mask == "detector":  # the EgoDeformer's target is what the pipeline has: the detector's silhouette
        from egoavatar.cli.ik import detector_joints

        detected = np.load(detector_joints(str(avatar), dataset))["silhouette"]

    def ego_labels(t: int):
        labels = cv2.imread(str(dataset / "labels" / "ego" / f"{t:06d}.png"), cv2.IMREAD_GRAYSCALE)
        if labels is None:
            raise InvalidInputError(f"{dataset}: missing labels/ego/{t:06d}.png")
        return body_target(labels)

    def ego_inputs(t: int):
        body, ignore = ego_labels(t)
        if detected is not None:
            body = detected[t] > 0
        return body, ignore, ego_camera_at(ego0, motion["head_pose"][t])

    def ego_iou(verts: np.ndarray, t: int) -> float:  # against the ground-truth silhouette, always
        from egoavatar.silhouette import RenderCameras, render_silhouettes

        body, ignore = ego_labels(t)
        cam = ego_camera_at(ego0, motion["head_pose"][t])
        sil = render_silhouettes(torch.from_numpy(np.asarray(verts, np.float32)), char.template.faces,
                                 RenderCameras.from_cameras([cam]))[0].numpy() >= 0.5
        return mask_iou(sil & ~ignore, body)

    def run_ego(verts_all: np.ndarray, cfg, idx: np.ndarray) -> tuple[np.ndarray, float]:
        """Refine the frames ``idx`` in order with one session -> refined [len(idx), V, 3], ms/frame."""
        sess = EgoDeformerSession(char, cfg)
        out, ms = [], []
        for t in idx:
            body, ignore, cam = ego_inputs(int(t))
            r = sess.step(verts_all[t], body, cam, ignore)
            out.append(r.vertices)
            ms.append(r.ms)
        return np.stack(out), float(np.median(ms))

    t0 = time.perf_counter()
    th = theta_source(theta, char, motion, seed, avatar, dataset)
    log(f"θ source {theta}: {time.perf_counter() - t0:.1f} s")
    windows = motion_windows(torch.from_numpy(th))
    with torch.no_grad():
        lbs = torch.cat([char.pose(windows[i:i + 64, -1]) for i in range(0, T, 64)]).numpy()
    md_v = md.clip(th)
    ms = {"lbs_only": _median_ms(lambda: char.pose(windows[:1, -1]), 20),
          "motion_deformer": _median_ms(lambda: md(windows[:1].numpy()), 50)}
    presets = ["realtime", "quality"] if preset_name == "both" else [preset_name]
    result: dict = {"avatar": bundle.subject, "dataset": str(dataset), "theta_source": theta, "mask_source": mask,
                    "every": every,
                    "frames_evaluated": len(frames), "head_excluded": True, "p2sd_to": "full-resolution ground truth",
                    "presets": {}}
    md_p2sd = p2sd_cm(md_v[frames], frames)
    p2sd = {"lbs_only": p2sd_cm(lbs[frames], frames), "motion_deformer": md_p2sd}
    iou_before = float(np.mean([ego_iou(md_v[t], int(t)) for t in frames]))
    log(f"lbs {p2sd['lbs_only']:.3f} cm, motion_deformer {md_p2sd:.3f} cm, IoU {iou_before:.4f}")
    main_preset = presets[0]
    for name in presets:
        if name == "realtime":  # streaming over every frame (warm start and filter need consecutive frames)
            cfg = ego_preset("realtime")
            refined_all, ms_ego = run_ego(md_v, cfg, np.arange(T))
            refined, idx = refined_all[frames], frames
        else:  # 1000 iterations per frame on a few frames spread over the sequence; no temporal filter
            cfg = ego_preset("quality", filter_cutoff_hz=0.0)
            idx = frames[np.unique(np.linspace(0, len(frames) - 1, max(1, quality_frames)).round().astype(int))]
            refined, ms_ego = run_ego(md_v, cfg, idx)
        entry = {"frames": len(idx), "iterations": cfg.iterations, "ms_per_frame": ms_ego,
                 "p2sd_cm": {"motion_deformer": p2sd_cm(md_v[idx], idx),
                             "motion_deformer+ego_deformer": p2sd_cm(refined, idx)},
                 "silhouette_iou_before": float(np.mean([ego_iou(md_v[t], int(t)) for t in idx])),
                 "silhouette_iou_after": float(np.mean([ego_iou(refined[k], int(t)) for k, t in enumerate(idx)]))}
        result["presets"][name] = entry
        ms[f"ego_deformer_{name}"] = ms_ego
        log(f"{name}: {entry}")
    p2sd["motion_deformer+ego_deformer"] = result["presets"][main_preset]["p2sd_cm"]["motion_deformer+ego_deformer"]
    iou_after = result["presets"][main_preset]["silhouette_iou_after"] if main_preset == "realtime" else None
    if theta == "gt":
        p2sd["gt_motion"] = p2sd["motion_deformer+ego_deformer"]
        gt_stages = {"lbs_only": p2sd["lbs_only"], "motion_deformer": md_p2sd}
    else:
        gt_th = np.asarray(motion["theta"], dtype=np.float32)
        gt_md = md.clip(gt_th)
        gt_ref, _ = run_ego(gt_md, ego_preset("realtime"), np.arange(T))
        with torch.no_grad():
            gt_lbs = torch.cat([char.pose(torch.from_numpy(gt_th[i:i + 64])) for i in range(0, T, 64)]).numpy()
        p2sd["gt_motion"] = p2sd_cm(gt_ref[frames], frames)
        gt_stages = {"lbs_only": p2sd_cm(gt_lbs[frames], frames), "motion_deformer": p2sd_cm(gt_md[frames], frames)}
    result["p2sd_cm"] = p2sd
    result["p2sd_cm_gt_motion_stages"] = gt_stages
    result["ego_deformer_preset"] = main_preset
    result["silhouette_iou_before"] = iou_before if main_preset == "realtime" else \
        result["presets"][main_preset]["silhouette_iou_before"]
    result["silhouette_iou_after"] = iou_after if iou_after is not None else \
        result["presets"][main_preset]["silhouette_iou_after"]
    result["ms_per_frame"] = ms
    result["threads"] = {"motion_deformer": 1, "ego_deformer": 2}
    result["seconds"] = time.perf_counter() - t0
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(result, indent=1) + "\n")
    return result
