"""EgoDeformer (paper §4.4, supp.): per-frame test-time refinement of the surface against the ego silhouette.

A coordinate MLP F (4 layers: three of Linear + BatchNorm + ReLU with 64 channels, then a linear
layer with 3 outputs) maps each vertex v of the MotionDeformer's surface M to a displacement;
M' = v + F(v). Per frame, Adam (lr 1e-3, weight decay 1e-4) minimises
    w_sil E_Sil + w_lap E_Lap + w_ARAP E_ARAP (+ w_anchor E_anchor),   w_sil = 800, w_lap = 0.1, w_ARAP = 2
with our normalisations (the paper gives none):
    E_Sil    mean over pixels of (Π(M') − I_Sil)², Π our soft fisheye rasteriser (``egoavatar.silhouette``);
             pixels marked "ignore" (the headset, which hides the body but is not part of the mesh) do not count;
    E_Lap    mean over vertices of ‖(L F)_i‖² in cm², L the uniform 1-ring Laplacian: the displacement is
             smooth while the MotionDeformer's folds (L v) are kept;
    E_ARAP   Σ_k mean_{i∈C(k)} ‖v_i + F(v_i) − (R_k v_i + t_k)‖₁ in cm over the five exposed parts (head,
             hands, feet), (R_k, t_k) the rigid fit (Kabsch, by SVD) of each part's vertices before -> after,
             held fixed within an iteration as in ARAP's local step;
    E_anchor mean ‖F(v)‖² in cm² (ours): a single view constrains only the silhouette's contour, and
             without it the smooth field drifts what the camera cannot see (feet moved by 13 cm in our
             first trials) — nothing else in the energy penalises rigid or smooth motion.
Presets: ``quality`` is the paper's (1000 iterations, a fresh MLP per frame whose input is v in the
ego camera frame, the last layer started near zero: a "small initial deformation"); ``realtime``
warm-starts from the previous frame's MLP and Adam state, runs three iterations at half resolution,
and feeds the MLP the rest-pose template instead of v, so that yesterday's weights still describe
the same body points when the limbs have moved. Both run on one thread (``threads``). A causal
first-order low-pass filter (``LowPassFilter``) smooths over time; by default it filters the
refinement M' − M rather than the vertices, which would make the avatar lag its skeletal motion
(at 1 m/s and a 4 Hz cut-off, by ~1.5 cm).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor, nn

from egoavatar.cameras import Camera
from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.errors import InvalidInputError
from egoavatar.headset import LABEL_HEADSET
from egoavatar.motion_deformer import gather_matrix, mesh_edges, neighbour_table
from egoavatar.silhouette import RenderCameras, SoftRasterSettings, iou, render_silhouettes, silhouette_loss


@dataclass(frozen=True)
class EgoDeformerConfig:
    iterations: int = 1000
    lr: float = 1e-3
    weight_decay: float = 1e-4
    w_sil: float = 800.0
    w_lap: float = 0.1
    w_arap: float = 2.0
    w_anchor: float = 1.0  # ours: mean ‖F(v)‖² (cm²) keeps what the ego view cannot see where the MotionDeformer put it
    hidden: int = 64
    mlp_input: str = "posed"  # "posed": v in the ego camera frame (the paper's F(v)); "canonical": the rest template
    output_scale: float = 0.1  # metres per unit of the MLP's output
    init_std: float = 1e-3  # last-layer weights: |F(v)| starts at ~ init_std × √hidden × output_scale (< 1 mm)
    warm_start: bool = False  # keep the MLP (and Adam's state) from the previous frame
    # warm starts only: optimise on every k-th frame; the frames between apply the kept MLP unchanged (its field
    # over the rest shape moves with the body), behind the low-pass filter
    refine_every: int = 1
    # warm starts only: a cycle's ``iterations`` run one per frame on its first ``iterations`` frames instead of all
    # on its first (the same work a cycle, without a spike of latency every k-th frame); needs iterations ≤ k. Such
    # a frame shows the surface before its step (the step's result shows from the next frame on), which saves the
    # MLP's second forward pass
    spread_iterations: bool = False
    # warm starts only: a frame due for optimisation first renders the kept surface (no gradients) and optimises
    # only if its ego silhouette IoU with the target is below this; 1.0 always optimises
    refine_below_iou: float = 1.0
    render_scale: float = 1.0  # silhouette resolution relative to the ego image
    coarse_fraction: float = 0.3  # the first part of the iterations renders at half of render_scale
    sigma_px: float = 1.0  # soft edge of the rasteriser (pixels at the render resolution)
    reach_px: float = 3.0
    filter_cutoff_hz: float = 4.0  # causal low-pass; 0 disables
    filter_target: str = "offsets"  # "offsets" (M' − M) or "vertices" (M')
    fps: float = 25.0
    seed: int = 0
    # torch intra-op threads while refining: each op is small ([V, 64]), and with 2 threads on a busy
    # machine every op waits for a descheduled worker (docs/BENCHMARKS.md, "Figures from code comments")
    threads: int = 1


PRESETS: dict[str, EgoDeformerConfig] = {
    # the paper: 1000 iterations per frame from a fresh MLP
    "quality": EgoDeformerConfig(),
    # the live pipeline: warm-started (a field over the body's rest shape, so the previous frame's weights
    # still describe the same body points), three iterations at half resolution in every four frames, one a frame
    # on the first three (the same surface as all three on one frame without its latency spike), a stronger
    # anchor (every fourth frame: a quarter of the cost for almost the same surface, chosen on validation;
    # docs/BENCHMARKS.md, issue #25)
    "realtime": EgoDeformerConfig(iterations=3, warm_start=True, mlp_input="canonical", render_scale=0.5,
                                  coarse_fraction=0.0, reach_px=2.0, w_anchor=10.0, refine_every=4,
                                  spread_iterations=True),
}


def preset(name: str, **overrides) -> EgoDeformerConfig:
    if name not in PRESETS:
        raise InvalidInputError(f"unknown EgoDeformer preset {name!r}; known: {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)


# ----------------------------------------------------------------------------- pure functions
def rigid_fit(
    src: Tensor,  # [..., P, 3]
    dst: Tensor,  # [..., P, 3]
    weight: Tensor | None = None,  # [..., P] of each point (0: not in the fit), default all 1
) -> tuple[Tensor, Tensor]:  # R [..., 3, 3], t [..., 3] minimising Σ w ‖R src + t − dst‖² (no reflection)
    """Least-squares rigid transform (Kabsch, by SVD of the cross-covariance), batched over leading dims."""
    w = (torch.ones_like(src[..., 0]) if weight is None else weight.to(src))[..., None]  # [..., P, 1]
    n = w.sum(-2)  # [..., 1]
    mu_s, mu_d = (w * src).sum(-2) / n, (w * dst).sum(-2) / n  # [..., 3]
    H = (w * (src - mu_s[..., None, :])).mT @ (dst - mu_d[..., None, :])  # [..., 3, 3]
    U, _, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.linalg.det(Vh.mT @ U.mT))
    one = torch.ones_like(d)
    D = torch.stack([one, one, torch.where(d == 0, one, d)], dim=-1)  # diag(1, 1, ±1)
    R = Vh.mT @ (D[..., :, None] * U.mT)
    return R, mu_d - (R @ mu_s[..., None])[..., 0]


def part_table(
    parts: list[Tensor],  # vertex indices C(k) of each of K parts
) -> tuple[Tensor, Tensor]:  # index [K, P] (padded with 0), member [K, P] bool (False on the padding)
    """The parts as one padded table (for ``arap_energy_cm``, all parts in one batch)."""
    P = max(len(idx) for idx in parts)
    index = torch.zeros(len(parts), P, dtype=torch.long)
    member = torch.zeros(len(parts), P, dtype=torch.bool)
    for k, idx in enumerate(parts):
        index[k, : len(idx)] = idx
        member[k, : len(idx)] = True
    return index, member


def arap_energy_cm(
    before: Tensor,  # [V, 3] v
    after: Tensor,  # [V, 3] v + F(v)
    parts: tuple[Tensor, Tensor],  # ``part_table``: index [K, P], member [K, P]
) -> Tensor:  # []
    """Σ_k mean_{i∈C(k)} ‖v'_i − (R_k v_i + t_k)‖₁ (cm), (R_k, t_k) each part's rigid fit (held fixed)."""
    index, member = parts
    src, dst = before[index], after[index]  # [K, P, 3]
    with torch.no_grad():
        R, t = rigid_fit(src.double(), dst.double(), member)
    fitted = src @ R.mT.to(dst) + t.to(dst)[:, None, :]
    residual = (dst - fitted).abs().sum(-1) * member  # [K, P]
    return (residual.sum(-1) / member.sum(-1)).sum() * 100.0


class _ConstantSparseMatmul(torch.autograd.Function):
    """A x for a constant sparse CSR A [n, m], its transpose At [m, n] precomputed for the backward (At g)."""

    @staticmethod
    def forward(ctx, A: Tensor, At: Tensor, x: Tensor) -> Tensor:  # x [m, C] -> [n, C]
        ctx.At = At
        return A @ x

    @staticmethod
    def backward(ctx, grad: Tensor):
        return None, None, ctx.At @ grad


def laplacian_operator(
    faces: Tensor,  # [F, 3]
    num_vertices: int,
) -> tuple[Tensor, Tensor]:  # I − L and its transpose, sparse CSR [V, V]; L the uniform 1-ring mean
    """The uniform Laplacian of a mesh, F_i − mean_{j∈1-ring} F_j, as a constant operator."""
    import warnings

    V = num_vertices
    idx, inv = neighbour_table(mesh_edges(faces.numpy()), V)
    L = gather_matrix(torch.as_tensor(idx), torch.as_tensor(inv), V)
    eye = torch.arange(V)
    A = torch.sparse_coo_tensor(torch.cat([torch.stack([eye, eye]), L.indices()], 1),
                                torch.cat([torch.ones(V), -L.values()]), (V, V), check_invariants=True).coalesce()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return A.to_sparse_csr(), A.t().coalesce().to_sparse_csr()


def laplacian_energy_cm2(
    lap: tuple[Tensor, Tensor],  # ``laplacian_operator``
    displacement: Tensor,  # [V, 3]
) -> Tensor:  # []
    """Mean ‖F_i − mean_{j∈1-ring} F_j‖² in cm²."""
    return _ConstantSparseMatmul.apply(*lap, displacement).square().sum(-1).mean() * 1e4


def lowpass_alpha(cutoff_hz: float, fps: float) -> float:
    """Smoothing factor of a first-order causal low-pass at ``cutoff_hz`` (1 = no filtering)."""
    if cutoff_hz <= 0:
        return 1.0
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz / fps)


# ----------------------------------------------------------------------------- state
class LowPassFilter:
    """Causal exponential smoothing y_τ = y_{τ−1} + α (x_τ − y_{τ−1}), y_0 = x_0 (constants pass unchanged)."""

    def __init__(self, alpha: float):
        if not 0.0 < alpha <= 1.0:
            raise InvalidInputError(f"low-pass alpha must be in (0, 1], got {alpha}")
        self.alpha = alpha
        self.state: np.ndarray | None = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self.state is None or self.state.shape != x.shape:
            self.state = x.copy()
        else:
            self.state = self.state + self.alpha * (x - self.state)
        return self.state.copy()

    def reset(self) -> None:
        self.state = None


class DeformationMLP(nn.Module):
    """F(v): 3 -> 64 -> 64 -> 64 (Linear + BatchNorm + ReLU) -> 3 (Linear), output × output_scale.

    The Linear layers before BatchNorm have no bias: training-mode BatchNorm removes any per-channel
    constant, so a bias there changes nothing but costs a broadcast copy per layer and call. BatchNorm
    always runs on batch statistics (the MLP is never put in eval mode), so it keeps no running ones: a
    forward pass then leaves the state dict as it was."""

    def __init__(self, hidden: int = 64, output_scale: float = 0.1, init_std: float = 1e-3):
        super().__init__()
        layers: list[nn.Module] = []
        width = 3
        for _ in range(3):
            linear = nn.Linear(width, hidden)  # (drawn with its bias, so the initialisation is the same)
            linear.register_parameter("bias", None)  # BatchNorm subtracts the batch mean: a bias would cancel
            # ReLU in place: BatchNorm keeps no output
            layers += [linear, nn.BatchNorm1d(hidden, track_running_stats=False), nn.ReLU(inplace=True)]
            width = hidden
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(hidden, 3)
        nn.init.normal_(self.head.weight, std=init_std)
        nn.init.zeros_(self.head.bias)
        self.output_scale = output_scale

    def forward(self, x: Tensor) -> Tensor:  # [V, 3] -> [V, 3]
        return self.head(self.body(x)) * self.output_scale


@dataclass
class StepResult:
    vertices: np.ndarray  # [V, 3] refined (and filtered) surface
    raw: np.ndarray  # [V, 3] refined before the temporal filter
    energy: dict[str, float] = field(default_factory=dict)  # final energy terms
    iterations: int = 0
    ms: float = 0.0


# BatchNorm's running statistics, in the MLP states of earlier versions (now none are kept)
_RUNNING_STATS = ("running_mean", "running_var", "num_batches_tracked")


def _clone_tree(tree):
    """A copy of nested dicts/lists/tuples whose tensors are cloned (state dicts share their tensors' storage)."""
    if isinstance(tree, Tensor):
        return tree.detach().clone()
    if isinstance(tree, dict):
        return type(tree)((k, _clone_tree(v)) for k, v in tree.items())
    if isinstance(tree, (list, tuple)):
        return type(tree)(_clone_tree(v) for v in tree)
    return tree


def body_target(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego part labels [H, W] -> (body silhouette, ignore mask) [H, W] bool: the headset is ignored."""
    lab = np.asarray(labels)
    return (lab > 0) & (lab < LABEL_HEADSET), lab == LABEL_HEADSET


def _resize(mask: np.ndarray, width: int, height: int) -> np.ndarray:
    import cv2

    m = np.asarray(mask, dtype=np.float32)
    if m.shape == (height, width):
        return m
    return cv2.resize(m, (width, height), interpolation=cv2.INTER_AREA)


class EgoDeformerSession:
    """One user's stream: per frame, refine the MotionDeformer surface against the ego silhouette."""

    def __init__(self, char: Character, config: EgoDeformerConfig | str = "realtime"):
        self.config = cfg = preset(config) if isinstance(config, str) else config
        self.char = char
        self.faces = char.template.faces
        self.lap = laplacian_operator(self.faces, char.num_vertices)
        # the silhouette is rendered without the head: the headset camera sits in front of the face, so in its
        # image the head is behind the headset, never in the body silhouette it is fitted to
        head = char.template.parts == S.PARTS.index("head")
        self.silhouette_faces = self.faces[~head[self.faces].any(1)]
        parts = char.template.parts
        self.parts = part_table([torch.nonzero(parts == S.PARTS.index(p)).squeeze(1) for p in S.ARAP_PARTS])
        self.filter = LowPassFilter(lowpass_alpha(cfg.filter_cutoff_hz, cfg.fps))
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.mlp: DeformationMLP | None = None
        self.opt: torch.optim.Optimizer | None = None
        self.frames = 0
        # the last state() handed out, while nothing has changed since: restoring it is a no-op
        self._issued: dict | None = None
        # warm starts over the canonical shape: the MLP's field F(T0) [V, 3] as of its last weights (the input
        # is the same every frame and BatchNorm runs on batch statistics, so it only changes when they do)
        self._field: Tensor | None = None

    def _fresh(self) -> None:
        cfg = self.config
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=self.gen)))
        self.mlp = DeformationMLP(cfg.hidden, cfg.output_scale, cfg.init_std)
        self.opt = torch.optim.Adam(self.mlp.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)

    def reset(self) -> None:
        """A new session: its MLP's initialisation depends only on the config's seed, not on which sessions this
        object served before (so any replica starts a session as any other would)."""
        self.gen = torch.Generator().manual_seed(self.config.seed)
        self.mlp, self.opt = None, None
        self.filter.reset()
        self.frames = 0
        self._issued, self._field = None, None

    def state(self) -> dict:
        """The session between frames as plain data: the MLP's and Adam's state dicts (None before the first
        optimised frame), the low-pass filter's value and the frame count. A snapshot: later frames do not
        change it."""
        self._issued = {"mlp": None if self.mlp is None else _clone_tree(self.mlp.state_dict()),
                        "opt": None if self.opt is None else _clone_tree(self.opt.state_dict()),
                        "filter": None if self.filter.state is None else np.array(self.filter.state),
                        "frames": self.frames}
        return self._issued

    def restore(self, state: dict | None) -> EgoDeformerSession:
        """Continue from ``state()`` (None: a fresh session) -> self; the operators built for the character stay.

        Restoring the state this object handed out last, with no frame stepped since, keeps the live MLP and
        optimiser instead of rebuilding them (the same values: the stream of one session on one replica)."""
        if state is not None and state is self._issued:
            return self
        self.reset()
        state = state or {}
        if state.get("mlp") is not None:
            self._fresh()
            self.mlp.load_state_dict({k: v for k, v in state["mlp"].items() if not k.endswith(_RUNNING_STATS)})
            self.opt.load_state_dict(_clone_tree(state["opt"]))  # Adam keeps the tensors it is given and steps them
        self.filter.state = state.get("filter")
        self.frames = state.get("frames", 0)
        return self

    def step(
        self,
        vertices: np.ndarray | Tensor,  # [V, 3] world, the MotionDeformer's surface M
        ego_mask: np.ndarray,  # [H, W] body silhouette (bool, or float in [0, 1], or uint8 0/255)
        ego_camera: Camera,  # this frame's fisheye (world_to_camera = inverse of the headset pose)
        ignore: np.ndarray | None = None,  # [H, W] bool pixels that do not count (e.g. headset)
    ) -> StepResult:
        """Refine one frame; returns M' (filtered) and the optimisation's final energies."""
        t0 = time.perf_counter()
        cfg = self.config
        self._issued = None  # the live session moves on (or fails part-way): a handed-out state no longer matches it
        threads = torch.get_num_threads()
        torch.set_num_threads(cfg.threads)
        try:
            raw, energy, iters = self._optimise(vertices, ego_mask, ego_camera, ignore)
        finally:
            torch.set_num_threads(threads)
        v = np.asarray(vertices, dtype=np.float64) if not isinstance(vertices, Tensor) \
            else vertices.detach().double().numpy()
        if cfg.filter_target == "vertices":
            out = self.filter(raw)
        elif cfg.filter_target == "offsets":
            out = v + self.filter(raw - v)
        else:
            raise InvalidInputError(f"filter_target must be 'offsets' or 'vertices', got {cfg.filter_target!r}")
        self.frames += 1
        return StepResult(out.astype(np.float32), raw.astype(np.float32), energy, iters,
                          (time.perf_counter() - t0) * 1e3)

    def _targets(self, ego_mask: np.ndarray, ignore: np.ndarray | None, cams: RenderCameras) -> tuple[Tensor, Tensor]:
        m = np.asarray(ego_mask)
        m = m.astype(np.float32) / (255.0 if m.dtype == np.uint8 and m.max() > 1 else 1.0)
        w = np.ones_like(m) if ignore is None else 1.0 - np.asarray(ignore, dtype=np.float32)
        tgt = torch.from_numpy(_resize(m, cams.width, cams.height))[None]
        wt = torch.from_numpy((_resize(w, cams.width, cams.height) > 0.999).astype(np.float32))[None]
        return tgt, wt

    def _agrees(self, kept: Tensor, targets: tuple[Tensor, Tensor], cams: RenderCameras,
                raster: SoftRasterSettings) -> bool:
        """Whether the kept surface's ego silhouette already matches the target (``_targets`` at ``cams``): IoU ≥
        ``refine_below_iou`` over the counted pixels, both thresholded at 0.5, at the optimisation's resolution."""
        tgt, wt = targets
        with torch.no_grad():
            sil = render_silhouettes(kept[None], self.silhouette_faces, cams, raster)
        counted = wt.numpy() > 0
        return iou((sil.numpy() >= 0.5) & counted, (tgt.numpy() >= 0.5) & counted) >= self.config.refine_below_iou

    def _optimise(self, vertices, ego_mask, ego_camera: Camera, ignore) -> tuple[np.ndarray, dict[str, float], int]:
        cfg = self.config
        v = torch.as_tensor(np.asarray(vertices, dtype=np.float32) if not isinstance(vertices, Tensor)
                            else vertices.detach().float())
        if v.shape != (self.char.num_vertices, 3) or not torch.isfinite(v).all():
            raise InvalidInputError(f"vertices must be finite [{self.char.num_vertices}, 3], got {tuple(v.shape)}")
        mask = np.asarray(ego_mask)
        if mask.shape != (ego_camera.height, ego_camera.width):
            raise InvalidInputError(f"ego mask {mask.shape} does not match the camera "
                                    f"({ego_camera.height}, {ego_camera.width})")
        if cfg.refine_every < 1 or (cfg.refine_every > 1 and not cfg.warm_start):
            raise InvalidInputError(f"refine_every must be ≥ 1, and > 1 only with warm starts, got {cfg.refine_every}")
        spread = cfg.spread_iterations
        if spread and (not cfg.warm_start or cfg.iterations > cfg.refine_every):
            raise InvalidInputError(f"spread_iterations needs warm starts and iterations ≤ refine_every, got "
                                    f"{cfg.iterations} iterations every {cfg.refine_every} frames")
        warm = self.mlp is not None and cfg.warm_start
        phase = self.frames % cfg.refine_every
        skip = warm and (phase >= cfg.iterations if spread else phase != 0)
        iterations = 1 if spread else cfg.iterations
        if self.mlp is None or not cfg.warm_start:
            self._fresh()
            self._field = None
        mlp, opt = self.mlp, self.opt
        assert mlp is not None and opt is not None
        full = RenderCameras.from_cameras([ego_camera])
        w2c = full.world_to_camera[0]
        if cfg.mlp_input == "posed":
            x = v @ w2c[:3, :3].T + w2c[:3, 3]  # vertices in the ego camera frame (metres)
        elif cfg.mlp_input == "canonical":
            x = self.char.template.vertices.float()  # the same point of the body every frame (for warm starts)
        else:
            raise InvalidInputError(f"mlp_input must be 'posed' or 'canonical', got {cfg.mlp_input!r}")
        R_cw = w2c[:3, :3].T  # camera -> world rotation of the displacement
        fine = full.scaled(cfg.render_scale) if cfg.render_scale != 1.0 else full
        raster = SoftRasterSettings(sigma_px=cfg.sigma_px, reach_px=cfg.reach_px)
        fine_targets = None
        if skip or (warm and cfg.refine_below_iou < 1.0):
            field_ = self._field
            if field_ is None or cfg.mlp_input != "canonical":
                mlp.train()
                with torch.no_grad():
                    field_ = mlp(x)
            kept = v + field_ @ R_cw.T
            if skip:  # a frame between two optimised ones
                return kept.double().numpy(), {}, 0
            fine_targets = self._targets(mask, ignore, fine)
            if self._agrees(kept, fine_targets, fine, raster):  # the kept surface already matches the silhouette
                return kept.double().numpy(), {}, 0
        coarse = full.scaled(cfg.render_scale * 0.5)
        targets = {id(fine): fine_targets if fine_targets is not None else self._targets(mask, ignore, fine)}
        if cfg.coarse_fraction > 0:
            targets[id(coarse)] = self._targets(mask, ignore, coarse)
        n_coarse = int(cfg.coarse_fraction * iterations)
        mlp.train()
        energy: dict[str, Tensor] = {}
        for it in range(iterations):
            cams = coarse if it < n_coarse else fine
            tgt, wt = targets[id(cams)]
            disp = mlp(x) @ R_cw.T
            refined = v + disp
            sil = render_silhouettes(refined[None], self.silhouette_faces, cams, raster)
            energy = {"sil": silhouette_loss(sil, tgt, wt), "lap": laplacian_energy_cm2(self.lap, disp),
                      "arap": arap_energy_cm(v, refined, self.parts), "anchor": disp.square().sum(-1).mean() * 1e4}
            total = sum(getattr(cfg, "w_" + k) * e for k, e in energy.items())
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
        if spread:  # the surface before this frame's step; its result shows from the next frame on
            refined, self._field = refined.detach(), None
        else:
            with torch.no_grad():
                field_ = mlp(x)
                refined = v + field_ @ R_cw.T  # batch statistics of this frame's vertices, as in optimisation
            self._field = field_ if cfg.mlp_input == "canonical" else None
        out = {k: float(e.detach()) for k, e in energy.items()}
        if energy:
            out["total"] = sum(getattr(cfg, "w_" + k) * e for k, e in out.items())
        return refined.double().numpy(), out, iterations
