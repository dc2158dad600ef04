"""Clothing the character: deformation that linear blend skinning cannot explain.

Three effects on top of the skinned full-resolution body (paper §4.3–4.4 motivate each):
- secondary motion: damped springs on the embedded-graph nodes chase their skinned positions, so
  loose regions (hems, sleeves, a skirt) lag, swing and settle with the motion history;
- pose-dependent wrinkles: normal-direction folds in bands around flexing joints (elbows, knees,
  hips, waist), plus for S3 a fold field over the whole blouse that moves with the pose;
- stochastic, motion-independent movement: a seeded Ornstein–Uhlenbeck process per node, so one
  pose does not determine the surface (the one-to-many mapping the EgoDeformer addresses).
Every garment also has a thickness along the normal, and displacements never point into the body
(the inward normal component is removed), so there is no gross interpenetration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.subjects import GARMENTS

_G = {name: i for i, name in enumerate(GARMENTS)}


@dataclass(frozen=True)
class GarmentStyle:
    thickness: float  # metres along the normal
    looseness: float  # 0 (follows skinning) .. 1 (free to swing), base value over the garment
    hem_looseness: float  # near its free edges (hem, sleeve ends, trouser cuffs)
    max_swing: float  # metres, cap of the dynamic displacement
    wrinkle: float  # metres, amplitude of pose-dependent folds


# subject -> garment id -> style
STYLES: dict[str, dict[int, GarmentStyle]] = {
    "s1": {_G["upper"]: GarmentStyle(0.007, 0.30, 0.95, 0.05, 0.006),
           _G["trousers"]: GarmentStyle(0.005, 0.12, 0.45, 0.025, 0.005),
           _G["shoes"]: GarmentStyle(0.008, 0.0, 0.0, 0.0, 0.0)},
    "s2": {_G["upper"]: GarmentStyle(0.004, 0.25, 0.80, 0.04, 0.004),
           _G["trousers"]: GarmentStyle(0.005, 0.12, 0.45, 0.025, 0.005),
           _G["shoes"]: GarmentStyle(0.008, 0.0, 0.0, 0.0, 0.0)},
    "s3": {_G["upper"]: GarmentStyle(0.012, 0.55, 1.00, 0.07, 0.010),
           _G["skirt"]: GarmentStyle(0.018, 0.80, 1.00, 0.11, 0.008),
           _G["trousers"]: GarmentStyle(0.003, 0.05, 0.20, 0.015, 0.003),
           _G["shoes"]: GarmentStyle(0.008, 0.0, 0.0, 0.0, 0.0)},
}

# (joint, DoF, sign making flexion positive, band half-width m, fold wavelength m)
WRINKLE_JOINTS: tuple[tuple[str, str, float, float, float], ...] = (*tuple(spec for side in ("left", "right") for spec in ((f"{side}_elbow", f"{side}_elbow_x", 1.0, 0.07, 0.028), (f"{side}_knee", f"{side}_knee_x", 1.0, 0.08, 0.032), (f"{side}_hip", f"{side}_hip_x", -1.0, 0.07, 0.035))), ("spine_lower", "spine_lower_x", 1.0, 0.08, 0.03))

SPRING_HZ = (2.6, 1.1)  # natural frequency of a tight .. loose node
DAMPING_RATIO = 0.18
SUBSTEPS = 4
NOISE_STD = 0.004  # metres, stationary std of the motion-independent movement
NOISE_TAU = 0.45  # seconds, its correlation time
GRAVITY_SAG = 0.012  # metres of static sag of the loosest node


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[V, 3], [F, 3] -> area-weighted unit vertex normals [V, 3]."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    idx = faces.ravel()  # each face's normal onto its three corners (bincount: far faster than np.add.at)
    n = np.stack([np.bincount(idx, weights=np.repeat(fn[:, c], 3), minlength=len(vertices)) for c in range(3)], 1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _graph_smooth(values: np.ndarray, edges: np.ndarray, n: int, iterations: int, alpha: float) -> np.ndarray:
    deg = np.bincount(edges.ravel(), minlength=n).astype(np.float64)[:, None]
    out = values.astype(np.float64).copy()
    for _ in range(iterations):
        acc = np.stack([np.bincount(edges[:, 0], weights=out[edges[:, 1], c], minlength=n)
                        + np.bincount(edges[:, 1], weights=out[edges[:, 0], c], minlength=n)
                        for c in range(out.shape[1])], 1)
        mean = np.where(deg > 0, acc / np.maximum(deg, 1), out)
        out = out + alpha * (mean - out)
    return out


class ClothSimulator:
    """Stateful per-sequence clothing: call ``step(θ)`` once per frame, in order."""

    def __init__(self, char: Character, subject: str, fps: float = 25.0, seed: int = 0):
        self.char, self.fps = char, fps
        self.rng = np.random.default_rng(seed)
        styles = STYLES[subject]
        body, tmpl = char.body, char.template
        rest = body.vertices.numpy().astype(np.float64)
        self.faces = body.faces.numpy()
        garment = body.garment.numpy()
        dense = body.dense_weights().numpy()
        dom = dense.argmax(1)
        joint = {n: i for i, n in enumerate(S.JOINT_NAMES)}

        # free edges: hem below the waist line, sleeve ends at the forearm/wrist, cuffs near the ankle
        waist = char.joint_centers[joint["spine_lower"], 1].item()
        free = np.zeros(len(rest))
        torso = np.isin(dom, [joint[n] for n in ("root", "spine_lower")])
        free[torso] = np.clip((waist - rest[torso, 1]) / 0.12 + 0.4, 0, 1)
        for side in ("left", "right"):
            free[dom == joint[f"{side}_forearm"]] = 1.0
            free[dom == joint[f"{side}_elbow"]] = np.maximum(free[dom == joint[f"{side}_elbow"]], 0.5)
            knee = dom == joint[f"{side}_knee"]
            kc = char.joint_centers[joint[f"{side}_knee"], 1].item()
            free[knee] = np.clip((kc - rest[knee, 1]) / 0.35, 0, 1)
        if subject == "s2":  # short sleeves: the free edge is the upper arm
            for side in ("left", "right"):
                free[dom == joint[f"{side}_shoulder"]] = 1.0
        loose = np.zeros(len(rest))
        cap = np.zeros(len(rest))
        self.thickness = np.zeros(len(rest))
        self.wrinkle_amp = np.zeros(len(rest))
        for g, st in styles.items():
            m = garment == g
            loose[m] = st.looseness + (st.hem_looseness - st.looseness) * free[m]
            cap[m] = st.max_swing
            self.thickness[m] = st.thickness
            self.wrinkle_amp[m] = st.wrinkle
        self.body_looseness = loose
        self.clothed = (cap > 0)[:, None]  # skin and shoes never swing

        # graph nodes and body-vertex -> node interpolation weights
        nv = char.graph_node_vertex.numpy()
        node_body = char.template_body_vertex.numpy()[nv]
        self.edges = char.graph_edges.numpy()
        self.num_nodes = len(nv)
        self.node_body = node_body
        self.node_loose = _graph_smooth(loose[node_body][:, None], self.edges, self.num_nodes, 3, 0.5)[:, 0]
        self.node_cap = cap[node_body]
        from scipy.spatial import cKDTree

        tmpl_rest = tmpl.vertices.numpy().astype(np.float64)
        _, nearest_t = cKDTree(tmpl_rest).query(rest)
        self.body_nodes = char.vertex_nodes.numpy()[nearest_t]  # [Vb, K]
        d = np.linalg.norm(rest[:, None] - rest[node_body][self.body_nodes], axis=-1)
        w = np.clip(1 - d / (d.max(1, keepdims=True) * 1.25 + 1e-9), 0, None) ** 2
        self.body_node_w = w / np.maximum(w.sum(1, keepdims=True), 1e-12)

        # wrinkle bands
        frames = char.joint_frames.numpy().astype(np.float64)
        centers = char.joint_centers.numpy().astype(np.float64)
        self.bands = []
        for jname, dof, sign, half, wl in WRINKLE_JOINTS:
            j = joint[jname]
            parent = int(char.joint_parents[j])
            axis = frames[j][:, 1]
            s = (rest - centers[j]) @ axis
            around = np.arctan2((rest - centers[j]) @ frames[j][:, 2], (rest - centers[j]) @ frames[j][:, 0])
            near = np.isin(dom, [j, parent] + [k for k in range(S.NUM_JOINTS) if int(char.joint_parents[k]) == j])
            band = np.exp(-((s / half) ** 2)) * near * (self.wrinkle_amp > 0)
            phase = 1.3 * np.sin(2 * around + 0.7 * j)
            self.bands.append((S.DOF_NAMES.index(dof), sign, band, s, wl, phase))
        self.rest = rest
        self.rich = subject == "s3"
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None
        self.v = np.zeros((self.num_nodes, 3))
        self.prev_y: np.ndarray | None = None
        self.noise = self.rng.normal(size=(self.num_nodes, 3)) * NOISE_STD

    # ------------------------------------------------------------------ pieces
    def wrinkles(self, theta: np.ndarray) -> np.ndarray:
        """θ [54] -> pose-dependent fold height along the normal per body vertex [Vb] (m, ≥ 0)."""
        h = np.zeros(len(self.rest))
        for dof, sign, band, s, wl, phase in self.bands:
            flex = np.clip(sign * theta[dof] / 1.6, 0.0, 1.0)
            if flex > 0:
                h += flex * band * (0.5 + 0.5 * np.sin(2 * np.pi * s / wl + phase))
        if self.rich:
            drive = np.clip(np.abs(theta[[S.DOF_NAMES.index(n) for n in (
                "spine_middle_y", "spine_upper_y", "left_shoulder_z", "right_shoulder_z")]]).sum() / 1.5, 0.15, 1.0)
            u = self.rest @ np.array([0.8, 0.6, 0.0]) + 0.3 * theta[S.DOF_NAMES.index("spine_middle_y")]
            v = self.rest @ np.array([-0.5, 0.7, 0.5])
            h += drive * (0.5 + 0.25 * np.sin(2 * np.pi * u / 0.045) + 0.25 * np.sin(2 * np.pi * v / 0.06))
        return self.wrinkle_amp * np.clip(h, 0.0, 1.5)

    def _dynamics(self, y: np.ndarray, normals_nodes: np.ndarray) -> np.ndarray:
        dt = 1.0 / self.fps
        if self.x is None:
            self.x, self.prev_y = y.copy(), y.copy()
        hz = SPRING_HZ[0] + (SPRING_HZ[1] - SPRING_HZ[0]) * self.node_loose
        omega = (2 * np.pi * hz)[:, None]
        yd = (y - self.prev_y) / dt
        h = dt / SUBSTEPS
        sag = np.array([0.0, -1.0, 0.0]) * (GRAVITY_SAG * (2 * np.pi * SPRING_HZ[1]) ** 2)
        for k in range(1, SUBSTEPS + 1):
            target = self.prev_y + (y - self.prev_y) * (k / SUBSTEPS)
            acc = omega**2 * (target - self.x) - 2 * DAMPING_RATIO * omega * (self.v - yd) + sag * self.node_loose[:, None]
            self.v = self.v + h * acc
            self.x = self.x + h * self.v
        self.prev_y = y
        delta = _graph_smooth(self.x - y, self.edges, self.num_nodes, 2, 0.4) * self.node_loose[:, None]
        norm = np.linalg.norm(delta, axis=1, keepdims=True)
        delta = delta * np.minimum(1.0, self.node_cap[:, None] / np.maximum(norm, 1e-12))
        # motion-independent movement (OU process), spatially smoothed, on garment nodes only
        a = np.exp(-dt / NOISE_TAU)
        self.noise = a * self.noise + np.sqrt(1 - a * a) * NOISE_STD * self.rng.normal(size=self.noise.shape)
        smooth = _graph_smooth(self.noise, self.edges, self.num_nodes, 4, 0.5)
        delta = delta + smooth * (self.node_cap[:, None] > 0) * (0.4 + self.node_loose[:, None])
        inward = np.minimum((delta * normals_nodes).sum(1, keepdims=True), 0.0)
        return delta - inward * normals_nodes

    def step(self, theta: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """θ [54] -> (clothed body vertices [Vb, 3], skinned-only body vertices [Vb, 3])."""
        th = torch.as_tensor(np.asarray(theta, dtype=np.float32))[None]
        with torch.no_grad():
            lbs = self.char.pose_body(th)[0].double().numpy()
        normals = vertex_normals(lbs, self.faces)
        delta_nodes = self._dynamics(lbs[self.node_body], normals[self.node_body])
        delta = np.einsum("vk,vkc->vc", self.body_node_w, delta_nodes[self.body_nodes]) * self.clothed
        inward = np.minimum((delta * normals).sum(1, keepdims=True), 0.0)
        delta = delta - inward * normals
        height = self.thickness + self.wrinkles(np.asarray(theta, dtype=np.float64))
        return lbs + delta + height[:, None] * normals, lbs
