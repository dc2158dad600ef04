"""The Character: template mesh, 54-DoF skeleton, skinning weights, UV atlas, embedded graph.

One class holds the state (tensors); the math lives in ``kinematics``. One file per character:
safetensors tensors plus a JSON metadata block with a schema version.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from egoavatar.character import kinematics as K
from egoavatar.character import skeleton as S
from egoavatar.character.uv import uv_coverage
from egoavatar.errors import CharacterFileError, NotFoundError

FORMAT = "egoavatar.character"
SCHEMA_VERSION = 1


@dataclass
class SkinnedMesh:
    """A rest-pose mesh bound to the skeleton."""

    vertices: Tensor  # [V, 3] float32, rest pose, world frame
    faces: Tensor  # [F, 3] int64
    uv: Tensor  # [F, 3, 2] float32 per-corner texture coordinates in [0, 1]
    skin_joints: Tensor  # [V, 8] int64 joint indices (sparse 𝒲)
    skin_weights: Tensor  # [V, 8] float32, rows sum to 1
    parts: Tensor  # [V] int64 index into skeleton.PARTS
    garment: Tensor  # [V] int64 index into subjects.GARMENTS (0 = skin)

    def dense_weights(self, num_joints: int = S.NUM_JOINTS) -> Tensor:
        """-> [V, J] dense skinning weights."""
        W = torch.zeros(self.vertices.shape[0], num_joints, dtype=self.skin_weights.dtype)
        return W.scatter_add_(1, self.skin_joints, self.skin_weights)


@dataclass
class Character:
    meta: dict[str, Any]
    template: SkinnedMesh  # T0, ~4,890 vertices
    body: SkinnedMesh  # the full-resolution anny body (studio ground truth)
    joint_parents: Tensor  # [J] int64, -1 for the root
    joint_centers: Tensor  # [J, 3] rest joint positions
    joint_frames: Tensor  # [J, 3, 3] rest bone frames (columns x, y, z)
    theta_min: Tensor  # [54]
    theta_max: Tensor  # [54]
    keypoint_rest: Tensor  # [25, 3]
    keypoint_joint: Tensor  # [25] int64
    graph_nodes: Tensor  # [N, 3] embedded-graph node positions g_k
    graph_node_vertex: Tensor  # [N] template vertex each node sits on
    graph_edges: Tensor  # [E, 2] int64 node-node edges (i < j)
    vertex_nodes: Tensor  # [V, K] int64 nodes N(i) of each template vertex
    vertex_node_weights: Tensor  # [V, K] float32, rows sum to 1
    bone_rest_heads: Tensor  # [B, 3] rest heads of the anny bones (meta["bones"] names them)
    bone_joint: Tensor  # [B] int64 the joint each anny bone follows
    template_body_vertex: Tensor  # [V] int64 the body vertex each template vertex is (same rest position)
    poses: dict[str, Tensor] = field(default_factory=dict)  # named calibration poses, [54] each
    _dense: Tensor | None = field(default=None, repr=False)
    _body_dense: Tensor | None = field(default=None, repr=False)

    # ----------------------------------------------------------------- the character function
    @property
    def subject(self) -> str:
        return self.meta["subject"]

    @property
    def num_vertices(self) -> int:
        return int(self.template.vertices.shape[0])

    @property
    def num_nodes(self) -> int:
        return int(self.graph_nodes.shape[0])

    def skin_weights_dense(self) -> Tensor:
        if self._dense is None:
            self._dense = self.template.dense_weights()
        return self._dense

    def _slots(self) -> tuple[Tensor, Tensor]:
        return torch.as_tensor(S.joint_dof_slots()), torch.as_tensor(S.joint_dof_axes())

    def forward_kinematics(self, theta: Tensor) -> Tensor:
        """θ [B, 54] -> skinning transforms [B, J, 4, 4]."""
        slots, axes = self._slots()
        return K.forward_kinematics(
            theta, self.joint_parents.tolist(), self.joint_centers.to(theta),
            self.joint_frames.to(theta), slots.to(theta.device), axes.to(theta.device),
        )

    def keypoints(self, theta: Tensor, transforms: Tensor | None = None) -> Tensor:
        """θ [B, 54] -> the 25 keypoints [B, 25, 3] (world, metres)."""
        T = self.forward_kinematics(theta) if transforms is None else transforms
        return K.posed_points(T, self.keypoint_rest.to(T), self.keypoint_joint.to(T.device))

    def bone_heads(self, theta: Tensor) -> Tensor:
        """θ [B, 54] -> posed heads of every anny bone [B, nbones, 3]."""
        T = self.forward_kinematics(theta)
        return K.posed_points(T, self.bone_rest_heads.to(T), self.bone_joint.to(T.device))

    def deform(self, rotations: Tensor, translations: Tensor, offsets: Tensor | None = None) -> Tensor:
        """T(T0, α, t, d): α [B, N, 3, 3], t [B, N, 3], d [B, V, 3] -> canonical vertices [B, V, 3]."""
        return K.embedded_deformation(
            self.template.vertices.to(rotations), self.graph_nodes.to(rotations),
            self.vertex_nodes.to(rotations.device), self.vertex_node_weights.to(rotations),
            rotations, translations, offsets,
        )

    def skin(self, points: Tensor, transforms: Tensor) -> Tensor:
        """W(q, J(θ), 𝒲): canonical [B, V, 3] -> posed [B, V, 3]."""
        return K.linear_blend_skinning(points, self.skin_weights_dense().to(transforms), transforms)

    def pose(
        self,
        theta: Tensor,  # [B, 54]
        rotations: Tensor | None = None,  # [B, N, 3, 3]
        translations: Tensor | None = None,  # [B, N, 3]
        offsets: Tensor | None = None,  # [B, V, 3]
    ) -> Tensor:  # [B, V, 3]
        """M = W(T(T0, α, t, d), J(θ), 𝒲)  (paper eq. 1); omitted deformation terms are identity."""
        T = self.forward_kinematics(theta)
        if rotations is None and translations is None and offsets is None:
            q = self.template.vertices.to(theta).expand(theta.shape[0], -1, -1)
        else:
            B = theta.shape[0]
            R0, t0 = K.identity_deformation(B, self.num_nodes, theta.dtype, theta.device)
            q = self.deform(R0 if rotations is None else rotations,
                            t0 if translations is None else translations, offsets)
        return self.skin(q, T)

    def pose_clip(self, theta: Tensor | np.ndarray, chunk: int = 64) -> np.ndarray:  # [T, 54] -> [T, V, 3]
        """LBS of the template (``pose`` without deformation) over a whole clip, ``chunk`` frames at a time."""
        th = torch.as_tensor(theta, dtype=torch.float32)
        with torch.no_grad():
            return torch.cat([self.pose(th[i:i + chunk]) for i in range(0, len(th), chunk)]).numpy()

    def pose_body(self, theta: Tensor) -> Tensor:
        """θ [B, 54] -> the full-resolution body skinned by the same skeleton [B, Vb, 3]."""
        if self._body_dense is None:
            self._body_dense = self.body.dense_weights()
        T = self.forward_kinematics(theta)
        rest = self.body.vertices.to(theta).expand(theta.shape[0], -1, -1)
        return K.linear_blend_skinning(rest, self._body_dense.to(theta), T)

    def clamp(self, theta: Tensor) -> Tensor:
        """θ [..., 54] clamped to the DoF limits."""
        return K.clamp_to_limits(theta, self.theta_min, self.theta_max)

    def named_pose(self, name: str) -> Tensor:
        """-> θ [54] of a calibration pose ("rest", "apose", "tpose")."""
        if name == "rest":
            return torch.zeros(S.NUM_DOF)
        try:
            return self.poses[name].clone()
        except KeyError:
            known = ", ".join(["rest", *self.poses])
            raise NotFoundError(f"unknown pose {name!r}; known: {known}") from None

    # ----------------------------------------------------------------- persistence
    def save(self, path: str | Path) -> None:
        tensors: dict[str, Tensor] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name.startswith("_") or f.name == "meta":
                continue
            if isinstance(value, SkinnedMesh):
                for mf in fields(value):
                    tensors[f"{f.name}.{mf.name}"] = getattr(value, mf.name)
            elif f.name == "poses":
                for k, v in value.items():
                    tensors[f"poses.{k}"] = v
            else:
                tensors[f.name] = value
        # integers travel as int32 (or uint8 for small labels) to keep the committed files small
        small = {"template.skin_joints", "body.skin_joints", "template.parts", "body.parts",
                 "template.garment", "body.garment"}
        tensors = {
            k: (v.to(torch.uint8) if k in small else v.to(torch.int32)) if not v.is_floating_point()
            else v.float()
            for k, v in ((k, v.detach().contiguous().cpu()) for k, v in tensors.items())
        }
        metadata = {"format": FORMAT, "schema_version": str(SCHEMA_VERSION), "meta": json.dumps(self.meta)}
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        save_file(tensors, str(path), metadata=metadata)

    @classmethod
    def load(cls, path: str | Path) -> Character:
        path = Path(path)
        if not path.is_file():
            raise CharacterFileError(f"character file {path} does not exist")
        try:
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as fh:
                metadata = fh.metadata() or {}
            tensors = {k: v if v.is_floating_point() else v.long() for k, v in load_file(str(path)).items()}
        except (SafetensorError, OSError, ValueError) as exc:
            raise CharacterFileError(
                f"character file {path} is not a readable safetensors file (truncated or corrupt?): {exc}"
            ) from exc
        if metadata.get("format") != FORMAT:
            raise CharacterFileError(f"{path} is not an egoavatar character file (format={metadata.get('format')!r})")
        try:
            version = int(metadata.get("schema_version", ""))
        except ValueError:
            raise CharacterFileError(f"{path} has an invalid schema_version") from None
        if version > SCHEMA_VERSION:
            raise CharacterFileError(
                f"{path} has schema version {version}, newer than this egoavatar supports "
                f"({SCHEMA_VERSION}); upgrade egoavatar"
            )
        if version < 1:
            raise CharacterFileError(f"{path} has unsupported schema version {version}")
        try:
            meta = json.loads(metadata["meta"])
        except (KeyError, json.JSONDecodeError) as exc:
            raise CharacterFileError(f"{path} has no valid metadata block: {exc}") from None

        def take(name: str) -> Tensor:
            try:
                return tensors[name]
            except KeyError:
                raise CharacterFileError(f"{path} lacks the tensor {name!r}") from None

        meshes = {
            m: SkinnedMesh(**{mf.name: take(f"{m}.{mf.name}") for mf in fields(SkinnedMesh)})
            for m in ("template", "body")
        }
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name.startswith("_") or f.name in ("meta", "poses", "template", "body"):
                continue
            kwargs[f.name] = take(f.name)
        poses = {k.split(".", 1)[1]: v for k, v in tensors.items() if k.startswith("poses.")}
        char = cls(meta=meta, poses=poses, **meshes, **kwargs)
        char.validate(path)
        return char

    def validate(self, where: str | Path = "character") -> None:
        """Raise CharacterFileError if shapes disagree with each other or with the skeleton table."""
        V = self.num_vertices
        checks = [
            (self.joint_centers.shape == (S.NUM_JOINTS, 3), "joint_centers must be [J, 3]"),
            (self.theta_min.shape == (S.NUM_DOF,), "theta_min must be [54]"),
            (self.keypoint_rest.shape == (S.NUM_KEYPOINTS, 3), "keypoint_rest must be [25, 3]"),
            (self.template.skin_weights.shape[0] == V, "template skin weights do not match vertices"),
            (self.vertex_nodes.shape[0] == V, "vertex_nodes do not match template vertices"),
            (self.template.uv.shape == (*self.template.faces.shape, 2), "uv must be [F, 3, 2]"),
            (int(self.template.faces.max()) < V, "template faces index past the vertices"),
            (int(self.vertex_nodes.max()) < self.num_nodes, "vertex_nodes index past the nodes"),
            (self.template_body_vertex.shape == (V,), "template_body_vertex must be [V]"),
            (self.meta.get("dof_names") in (None, list(S.DOF_NAMES)), "DoF table differs from this egoavatar"),
        ]
        for ok, msg in checks:
            if not ok:
                raise CharacterFileError(f"{where}: {msg}")
        for name, x in (("template.vertices", self.template.vertices),
                        ("template.skin_weights", self.template.skin_weights)):
            if not torch.isfinite(x).all():
                raise CharacterFileError(f"{where}: {name} contains non-finite values")

    # ----------------------------------------------------------------- summaries
    def info(self) -> dict[str, Any]:
        """The facts `egoavatar character info` prints (measured on the loaded data, not copied)."""
        W = self.template.skin_weights.double()
        row_err = float((W.sum(1) - 1).abs().max())

        report = self.meta.get("build_report", {})
        return {
            "subject": self.subject,
            "schema_version": SCHEMA_VERSION,
            "anny_version": self.meta.get("anny_version"),
            "phenotype": self.meta.get("phenotype"),
            "vertices": self.num_vertices,
            "faces": int(self.template.faces.shape[0]),
            "dof": S.NUM_DOF,
            "joints": S.NUM_JOINTS,
            "keypoints": S.NUM_KEYPOINTS,
            "graph_nodes": self.num_nodes,
            "graph_edges": int(self.graph_edges.shape[0]),
            "max_skin_influences": int((self.template.skin_weights > 0).sum(1).max()),
            "max_skin_weight_row_error": row_err,
            "uv_coverage_256": uv_coverage(self.template.uv.numpy(), 256),
            "surface_error_cm": surface_error_cm(self)["mean_cm"],
            "hausdorff_cm": report.get("hausdorff_cm"),
            "body_vertices": int(self.body.vertices.shape[0]),
            "height_m": float(self.template.vertices[:, 1].max() - self.template.vertices[:, 1].min()),
            "poses": ["rest", *self.poses],
        }


def surface_error_cm(char: Character, samples: int = 20000, seed: int = 0) -> dict[str, float]:
    """Symmetric mean / max distance between the template and the full-resolution body (cm)."""
    import trimesh

    main = char.meta.get("body_main_faces")
    bf = char.body.faces.numpy() if main is None else char.body.faces.numpy()[:main]
    body = trimesh.Trimesh(char.body.vertices.numpy(), bf, process=False)
    tmpl = trimesh.Trimesh(char.template.vertices.numpy(), char.template.faces.numpy(), process=False)
    rng = np.random.default_rng(seed)
    d = []
    for src, dst in ((tmpl, body), (body, tmpl)):
        pts, _ = trimesh.sample.sample_surface(src, samples, seed=int(rng.integers(1 << 31)))
        _, dist, _ = trimesh.proximity.closest_point(dst, pts)
        d.append(dist)
    all_d = np.concatenate(d) * 100.0
    return {"mean_cm": float(all_d.mean()), "max_cm": float(all_d.max()),
            "template_to_body_mean_cm": float(d[0].mean() * 100), "body_to_template_mean_cm": float(d[1].mean() * 100)}
