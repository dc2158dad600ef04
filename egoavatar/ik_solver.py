"""IKSolver (paper §4.2): 54-DoF θ from noisy, incomplete world-space joints.

Per frame τ, minimise  E_Data + E_Temporal + E_DoFLimit + E_Reg  with the norms as the paper
writes them (not squared):
  E_Data     = w_d Σ_j c_j ‖J_j(θ) − Ĵ_j‖₂          (c_j: detection confidence, 0 = missing)
  E_Temporal = w_t Σ_j ‖J_j(θ) − J_j(θ^{τ−1})‖₂
  E_DoFLimit = w_l Σ_d |max(θ_d − θmax_d, θmin_d − θ_d, 0)|
  E_Reg      = w_r Σ_d |θ_d − θ̄_d|                  (θ̄: mean pose of the training motions; the six
                                                     global DoFs are not regularised)
Solver: Levenberg–Marquardt on iteratively reweighted least squares (a norm ‖r‖ is r²/‖r‖ with the
weight frozen per iteration), analytic Jacobians of the keypoints (revolute DoFs: ω × (p − c); the
root's rotation vector through the SO(3) left Jacobian), numpy float64, batched over frames.
Coarse-to-fine: first the global rotation and translation, then all 54 DoFs.
Streaming (``IKSession``, warm-started from the previous frame) and batch (``solve_batch``, all
frames at once, the temporal term coupling each frame to its neighbour's current estimate) share
``lm_solve``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.errors import InvalidInputError
from egoavatar.ik_kinematics import Rig, keypoints_and_jacobian

FLAG_OK = 0
FLAG_HELD = 1  # too few valid joints: previous pose held (or extrapolated)
FLAG_JUMP = 2  # the detections jumped implausibly far: treated as outliers, previous pose held
FLAG_RELOCALISED = 4  # a jump persisted: accepted, temporal term reset
FLAG_NAMES = {FLAG_HELD: "held", FLAG_JUMP: "jump_rejected", FLAG_RELOCALISED: "relocalised"}


@dataclass
class IKConfig:
    w_data: float = 1.0
    w_temporal: float = 0.1
    w_limit: float = 20.0
    w_reg: float = 0.02
    coarse_iterations: int = 3
    fine_iterations: int = 6
    cold_iterations: int = 30  # first frame of a session / batch initialisation (no warm start)
    damping: float = 1e-3
    irls_eps: float = 0.02  # metres / radians: below this a norm is treated as quadratic (Charbonnier-like)
    min_valid_joints: int = 4
    jump_threshold_m: float = 0.5  # median joint displacement in one frame that counts as a jump
    jump_patience: int = 5  # consecutive jump frames after which the new position is accepted
    extrapolate: bool = False  # when holding, continue the last velocity (damped) instead of freezing
    # E_Temporal's target J(θ^{τ−1}) + β (J(θ^{τ−1}) − J(θ^{τ−2})): β = 0 is the paper's (pulls towards the last
    # pose: lag on fast motion), β = 1 a constant-velocity prediction (docs/BENCHMARKS.md, IKSolver, session 7)
    temporal_velocity: float = 1.0
    # A warm-started fit whose mean joint error exceeds this (m) is re-solved from a cold start (and without the
    # temporal term), and the better of the fits is kept: the warm start can stay in a wrong local minimum for
    # many frames while the detections are good (docs/BENCHMARKS.md, MotionPrior, session 14). 0 turns it off.
    rescue_error_m: float = 0.05

    @classmethod
    def from_dict(cls, d: dict) -> IKConfig:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)


# ----------------------------------------------------------------------------- the solver
def _irls_weight(r_norm: np.ndarray, eps: float) -> np.ndarray:
    return 1.0 / np.maximum(r_norm, eps)


def energies(rig: Rig, cfg: IKConfig, theta, targets, conf, prev_kp, mean_theta) -> dict[str, np.ndarray]:
    """The four energies per frame [B] (for reporting and tests)."""
    kp, _ = keypoints_and_jacobian(rig, theta, need_jacobian=False)
    t = np.nan_to_num(targets)
    e = {"data": cfg.w_data * (conf * np.linalg.norm(kp - t, axis=-1)).sum(-1)}
    e["temporal"] = (cfg.w_temporal * np.linalg.norm(kp - prev_kp, axis=-1).sum(-1)) if prev_kp is not None else np.zeros(len(theta))
    viol = np.maximum(np.maximum(theta - rig.hi, rig.lo - theta), 0)
    e["limit"] = cfg.w_limit * np.abs(viol).sum(-1)
    e["reg"] = cfg.w_reg * np.abs(theta - mean_theta)[:, 6:].sum(-1)
    return e


def _objective(rig, cfg, theta, t, conf, prev_kp, mean_theta, reg_mask) -> tuple[np.ndarray, np.ndarray]:
    """The energy as written (non-squared norms) per frame [B], and the keypoints."""
    kp, _ = keypoints_and_jacobian(rig, theta, need_jacobian=False)
    e = cfg.w_data * (conf * np.linalg.norm(kp - t, axis=-1)).sum(-1)
    if prev_kp is not None:
        e = e + cfg.w_temporal * np.linalg.norm(kp - prev_kp, axis=-1).sum(-1)
    viol = np.maximum(np.maximum(theta - rig.hi, rig.lo - theta), 0)
    e = e + cfg.w_limit * viol.sum(-1) + cfg.w_reg * (np.abs(theta - mean_theta) * reg_mask).sum(-1)
    return e, kp


def wrap_root_rotation(
    theta: np.ndarray,  # [B, 54]
) -> np.ndarray:  # [B, 54], root rotation vector with angle ≤ π
    """The same rotation with its root rotation vector ω taken to |ω| ≤ π (ω − 2π ω/|ω| when |ω| > π).

    LM steps add to ω; a body turning on the spot would otherwise carry |ω| past π towards 2π, where
    the rotation vector's Jacobian is singular and the solver locks up (seen as 50+ cm failures)."""
    w = theta[:, 3:6]
    a = np.linalg.norm(w, axis=-1, keepdims=True)
    wrapped = np.where(a > np.pi, w * (1.0 - 2.0 * np.pi / np.maximum(a, 1e-12)), w)
    if not (a > np.pi).any():
        return theta
    out = theta.copy()
    out[:, 3:6] = wrapped
    return out


def lm_solve(
    rig: Rig,
    cfg: IKConfig,
    theta0: np.ndarray,  # [B, 54] warm start
    targets: np.ndarray,  # [B, K, 3] world joints (NaN allowed where conf = 0)
    conf: np.ndarray,  # [B, K] in [0, 1]
    prev_kp: np.ndarray | None,  # [B, K, 3] keypoints of θ^{τ−1} (None: no temporal term)
    mean_theta: np.ndarray,  # [54]
    free: np.ndarray,  # [54] bool, DoFs being optimised
    iterations: int,
) -> np.ndarray:  # [B, 54]
    """Levenberg–Marquardt on the IRLS form of the energy; a step is kept only if the energy drops."""
    theta = theta0.copy()
    t = np.nan_to_num(targets)
    B = theta.shape[0]
    idx = np.flatnonzero(free)
    n = len(idx)
    reg_mask = np.ones(S.NUM_DOF)
    reg_mask[:6] = 0.0
    lam = np.full(B, cfg.damping)
    energy, _ = _objective(rig, cfg, theta, t, conf, prev_kp, mean_theta, reg_mask)
    diag_idx = np.arange(n)
    for _ in range(iterations):
        kp, Jac = keypoints_and_jacobian(rig, theta)
        Jf = Jac[..., idx]  # [B, K, 3, n]
        r = kp - t
        wd = cfg.w_data * conf * _irls_weight(np.linalg.norm(r, axis=-1), cfg.irls_eps)  # [B, K]
        A = Jf.reshape(B, -1, n)  # [B, 3K, n]
        if prev_kp is not None:  # data and temporal rows share the keypoint Jacobian: one weighted product
            rt = kp - prev_kp
            wt = cfg.w_temporal * _irls_weight(np.linalg.norm(rt, axis=-1), cfg.irls_eps)
            w3 = np.repeat(wd + wt, 3, axis=1)  # [B, 3K]
            wr3 = (wd[..., None] * r + wt[..., None] * rt).reshape(B, -1)
        else:
            w3 = np.repeat(wd, 3, axis=1)
            wr3 = (wd[..., None] * r).reshape(B, -1)
        At = A.transpose(0, 2, 1)  # [B, n, 3K]
        H = At @ (A * w3[..., None])  # Σ w JᵀJ  [B, n, n]
        g = (At @ wr3[..., None])[..., 0]  # Σ w Jᵀ r  [B, n]
        th = theta[:, idx]
        viol = np.maximum(th - rig.hi[idx], 0) - np.maximum(rig.lo[idx] - th, 0)
        wl = cfg.w_limit * _irls_weight(np.abs(viol), cfg.irls_eps) * (viol != 0)
        # the limit hinge is zero inside the range: a small curvature there lets LM see the wall coming
        wl = wl + cfg.w_limit * 1e-3
        rr = (th - mean_theta[idx]) * reg_mask[idx]
        wr = cfg.w_reg * _irls_weight(np.abs(rr), cfg.irls_eps) * reg_mask[idx]
        H[:, diag_idx, diag_idx] += wl + wr
        g += wl * viol + wr * rr
        Hd = H.copy()
        Hd[:, diag_idx, diag_idx] += lam[:, None] * (1.0 + np.diagonal(H, axis1=1, axis2=2))
        step = -np.linalg.solve(Hd, g[..., None])[..., 0]
        cand = theta.copy()
        cand[:, idx] = th + step
        cand = wrap_root_rotation(cand)
        e_new, _ = _objective(rig, cfg, cand, t, conf, prev_kp, mean_theta, reg_mask)
        better = e_new <= energy
        theta[better] = cand[better]
        energy = np.where(better, e_new, energy)
        lam = np.clip(np.where(better, lam / 3.0, lam * 5.0), 1e-7, 1e4)
    return theta


@dataclass
class IKResult:
    theta: np.ndarray  # [B, 54]
    keypoints: np.ndarray  # [B, 25, 3]
    flags: np.ndarray  # [B] bit flags FLAG_*
    data_error_m: np.ndarray  # [B] mean distance of valid joints to the fit (NaN when none)


def _sanitise(joints: np.ndarray, conf: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (S.NUM_KEYPOINTS, 3):
        raise InvalidInputError(f"joints must be [T, 25, 3], got {tuple(joints.shape)}")
    c = np.ones(joints.shape[:2]) if conf is None else np.asarray(conf, dtype=np.float64)
    if c.shape != joints.shape[:2]:
        raise InvalidInputError(f"confidences must be [T, 25], got {tuple(c.shape)}")
    finite = np.isfinite(joints).all(-1) & np.isfinite(c)
    c = np.where(finite, np.clip(c, 0.0, 1.0), 0.0)
    return np.where(finite[..., None], joints, np.nan), c


class IKSolver:
    """The solver for one avatar: its rig, mean pose and configuration (stateless)."""

    def __init__(self, char: Character, mean_theta: np.ndarray | None = None, config: IKConfig | None = None):
        self.rig = Rig.from_character(char)
        self.config = config or IKConfig()
        mt = np.zeros(S.NUM_DOF) if mean_theta is None else np.asarray(mean_theta, dtype=np.float64)
        if mt.shape != (S.NUM_DOF,) or not np.isfinite(mt).all():
            raise InvalidInputError("mean pose must be 54 finite values")
        self.mean_theta = mt

    @classmethod
    def from_bundle(cls, bundle) -> IKSolver:
        """The ``ik`` component of an AvatarBundle (θ̄ and the weights, ``egoavatar ik build``)."""
        data = json.loads(bundle.path("ik").read_text())
        return cls(bundle.character(), np.array(data["mean_theta"]), IKConfig.from_dict(data.get("config", {})))

    def keypoints(self, theta: np.ndarray) -> np.ndarray:
        return keypoints_and_jacobian(self.rig, np.atleast_2d(theta), need_jacobian=False)[0]

    def _solve(self, theta0, targets, conf, prev_kp, cold: bool = False) -> np.ndarray:
        """Coarse (global rotation and translation) then fine (all 54 DoFs)."""
        cfg = self.config
        coarse = np.zeros(S.NUM_DOF, dtype=bool)
        coarse[:6] = True
        k = 3 if cold else 1
        theta = lm_solve(self.rig, cfg, theta0, targets, conf, prev_kp, self.mean_theta, coarse, k * cfg.coarse_iterations)
        return lm_solve(self.rig, cfg, theta, targets, conf, prev_kp, self.mean_theta, np.ones(S.NUM_DOF, bool),
                        cfg.cold_iterations if cold else cfg.fine_iterations)

    def session(self) -> IKSession:
        return IKSession(self)

    def solve_batch(self, joints: np.ndarray, conf: np.ndarray | None = None, sweeps: int = 3) -> IKResult:
        """A whole clip at once [T, 25, 3]: frames solved in parallel, temporal coupling by sweeps."""
        targets, c = _sanitise(joints, conf)
        T = len(targets)
        cfg = self.config
        valid = (c > 0).sum(1) >= cfg.min_valid_joints
        flags = np.where(valid, FLAG_OK, FLAG_HELD)
        # initial guess: root translation at the valid joints' centroid, mean pose elsewhere
        theta = np.tile(self.mean_theta, (T, 1))
        theta[:, :6] = 0.0
        rest_kp = self.keypoints(np.zeros((1, S.NUM_DOF)))[0]
        w = c / np.maximum(c.sum(1, keepdims=True), 1e-9)
        centroid = (np.nan_to_num(targets) * w[..., None]).sum(1)
        rest_centroid = (rest_kp[None] * w[..., None]).sum(1)
        theta[:, :3] = np.where(valid[:, None], centroid - rest_centroid, 0.0)
        theta = self._solve(theta, targets, c, None, cold=True)
        for _ in range(sweeps):
            kp = self.keypoints(theta)
            prev = np.concatenate([kp[:1], kp[:-1]])
            theta = lm_solve(self.rig, cfg, theta, targets, c, prev, self.mean_theta, np.ones(S.NUM_DOF, bool),
                             cfg.fine_iterations)
        # frames without enough joints: hold the last good pose (or the next one at the start)
        good = np.flatnonzero(valid)
        if len(good) == 0:
            theta[:] = 0.0
        else:
            for i in np.flatnonzero(~valid):
                prev = good[good < i]
                theta[i] = theta[prev[-1] if len(prev) else good[good > i][0]]
        kp = self.keypoints(theta)
        err = np.where(c > 0, np.linalg.norm(kp - np.nan_to_num(targets), axis=-1), np.nan)
        with np.errstate(invalid="ignore"):
            data_err = np.array([np.nan if not v or not np.isfinite(e).any() else np.nanmean(e) for v, e in zip(valid, err, strict=True)])
        return IKResult(theta, kp, flags, data_err)


@dataclass
class IKSessionState:
    """What an IKSession carries from one frame to the next (plain data: a pipeline keeps it between frames)."""

    theta: np.ndarray | None = None
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(S.NUM_DOF))
    keypoints: np.ndarray | None = None
    jump_count: int = 0
    keypoints_before: np.ndarray | None = None  # J(θ^{τ−2}), E_Temporal's velocity term


@dataclass
class IKSession:
    """Streaming IK for one session: one frame at a time, warm-started from the last frame."""

    solver: IKSolver
    theta: np.ndarray | None = None
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(S.NUM_DOF))
    keypoints: np.ndarray | None = None
    keypoints_before: np.ndarray | None = None  # J(θ^{τ−2})
    jump_count: int = 0

    def state(self) -> IKSessionState:
        """The session between frames: every field but the solver."""
        return IKSessionState(**{f.name: getattr(self, f.name) for f in fields(IKSessionState)})

    def restore(self, state: IKSessionState | None) -> IKSession:
        """Continue from ``state`` (None: a fresh session) -> self."""
        state = state or IKSessionState()
        for f in fields(IKSessionState):
            setattr(self, f.name, getattr(state, f.name))
        return self

    def step(self, joints: np.ndarray, conf: np.ndarray | None = None) -> IKResult:
        """joints [25, 3] world, conf [25] -> IKResult with B = 1."""
        targets, c = _sanitise(np.asarray(joints)[None], None if conf is None else np.asarray(conf)[None])
        cfg = self.solver.config
        valid = (c[0] > 0).sum() >= cfg.min_valid_joints
        flags = FLAG_OK
        if self.theta is None:
            if not valid:
                th = np.zeros((1, S.NUM_DOF))
                return self._finish(th, FLAG_HELD, targets, c, update=False)
            return self._finish(self.solver.solve_batch(targets, c, sweeps=0).theta, FLAG_OK, targets, c)
        if valid:
            disp = np.linalg.norm(targets[0] - self.keypoints, axis=-1)[c[0] > 0]
            if np.median(disp) > cfg.jump_threshold_m:
                self.jump_count += 1
                if self.jump_count < cfg.jump_patience:
                    return self._hold(FLAG_JUMP, targets, c)
                flags |= FLAG_RELOCALISED
                start = self.solver.solve_batch(targets, c, sweeps=0).theta
                self.jump_count = 0
                return self._finish(start, flags, targets, c)
            self.jump_count = 0
        if not valid:
            return self._hold(FLAG_HELD, targets, c)
        theta0 = self.theta[None] + (self.velocity[None] if cfg.extrapolate else 0.0)
        prev = self.keypoints
        if cfg.temporal_velocity and self.keypoints_before is not None:
            prev = prev + cfg.temporal_velocity * (self.keypoints - self.keypoints_before)
        th = self.solver._solve(theta0, targets, c, prev[None])
        if cfg.rescue_error_m > 0:
            error = _fit_error(self.solver.keypoints(th)[0], targets[0], c[0])
            if error > cfg.rescue_error_m:
                for cand in (self.solver._solve(theta0, targets, c, None), self.solver.solve_batch(targets, c, sweeps=0).theta):
                    e = _fit_error(self.solver.keypoints(cand)[0], targets[0], c[0])
                    if e < error:
                        th, error = cand, e
        return self._finish(th, flags, targets, c)

    def _hold(self, flag: int, targets, c) -> IKResult:
        th = self.theta[None].copy()
        if self.solver.config.extrapolate:
            th = th + self.velocity[None]
            self.velocity = self.velocity * 0.5
        return self._finish(th, flag, targets, c, update=self.solver.config.extrapolate)

    def _finish(self, theta: np.ndarray, flag: int, targets, c, update: bool = True) -> IKResult:
        kp = self.solver.keypoints(theta)
        if update:
            if self.theta is not None:
                self.velocity = theta[0] - self.theta
            self.keypoints_before = self.keypoints
            self.theta, self.keypoints = theta[0].copy(), kp[0].copy()
        data_err = np.array([_fit_error(kp[0], np.nan_to_num(targets[0]), c[0]) if (c[0] > 0).any() else np.nan])
        return IKResult(theta, kp, np.array([flag]), data_err)


def _fit_error(kp: np.ndarray, targets: np.ndarray, c: np.ndarray) -> float:
    """Mean distance (m) of fitted keypoints [25, 3] to the targets [25, 3] where the confidence [25] is > 0."""
    seen = c > 0
    return float(np.linalg.norm(kp[seen] - targets[seen], axis=-1).mean())


def config_dict(cfg: IKConfig) -> dict:
    return asdict(cfg)
