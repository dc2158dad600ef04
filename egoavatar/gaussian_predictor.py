"""GaussianPredictor (paper §5, supp. "Details about the GaussianPredictor").

One 3D Gaussian per UV texel covered by the template's atlas. Per frame: the posed, deformed mesh
gives every texel an initial position x̂, rotation φ̂ (its triangle's tangent frame) and normal n̂ by
barycentric interpolation; a UNet in UV space takes the normal map and the skeleton root position
and predicts per texel Δx (3), Δφ (quaternion, 4), SH colour of degree 3 (48), scale (3) and
opacity (1) — 59 channels. The Gaussian is (x̂ + Δx, φ̂ ⊗ Δφ, SH, scale, opacity), splatted by
``egoavatar.splatting.rasterization``.

Ours, for training speed on CPU: a learned UV-space base map (one 59-vector per texel, zero at start)
is added to the UNet's output. It holds what does not depend on the pose (the texture, mostly) and
converges in a few hundred steps, leaving the UNet the pose-dependent residual (wrinkles, shading);
in the exported ONNX it is a constant. ``TexelTable.is_head`` marks the head texels, which the
evaluation excludes (the paper's protocol: the headset hides the face at test time).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import roma
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from egoavatar.character import skeleton as S
from egoavatar.character.model import Character
from egoavatar.character.uv import rasterize_uv
from egoavatar.errors import ArtifactError, InvalidInputError
from egoavatar.splatting import rasterization
from egoavatar.texel_kernels import (
    LOG_SCALE_MAX,
    LOG_SCALE_MIN,
    OPACITY_BIAS,
    OPACITY_MIN,
    SCALE_UNIT,
    gaussians_from_maps,
    texel_frames,
    vertex_normals,
)

OUT_CHANNELS = 59  # Δx 3 + Δφ 4 + SH 48 + scale 3 + opacity 1
SH_DEGREE = 3
PRESETS = {"realtime": 128, "quality": 512, "medium": 256}
INT8_COMPONENT = "gaussian_predictor_int8"  # the realtime preset's model, when the bundle has one (quantize_onnx)
# kept in float by quantize_onnx: the 1×1 output convolution writes the 59 channels (colour, offsets) directly,
# and its int8 rounding cost 0.17 dB of hold-out PSNR where every other layer together cost 0.01 (docs/BENCHMARKS.md)
FLOAT_NODES = ("/unet/outc/Conv",)


@dataclass
class GaussianConfig:
    uv_resolution: int = 128
    width: float = 0.25  # channel multiplier of the supplementary's UNet (1.0 = 64/128/256/512/512)
    max_offset_m: float = 0.015
    sh_degree: int = SH_DEGREE
    base_map: bool = True  # a learned per-texel constant added to the UNet output (ours)
    # the DDC-style baseline of Table 1: a view-independent dynamic texture on the same mesh — only the
    # colour (SH degree 0) is predicted; the splats sit on the surface as fixed, opaque, texel-sized discs
    texture_only: bool = False

    @classmethod
    def from_dict(cls, d: dict) -> GaussianConfig:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


# ----------------------------------------------------------------------------- UV-space geometry
@dataclass
class TexelTable:
    """Which triangle covers each used texel and where (precomputed once per character and resolution)."""

    resolution: int
    rows: Tensor  # [N] int64
    cols: Tensor  # [N] int64
    face: Tensor  # [N] int64
    bary: Tensor  # [N, 3] float32
    is_head: Tensor  # [N] bool, texels of head triangles (the separately trained head Gaussians)
    texel_area: Tensor  # [N] float32, rest surface area each texel stands for (m²)

    @classmethod
    def build(cls, char: Character, resolution: int) -> TexelTable:
        f = char.template.faces.numpy()
        head = (char.template.parts.numpy()[f] == S.PARTS.index("head")).all(1)
        return cls.from_mesh(char.template.uv.numpy(), f, char.template.vertices.numpy(), head, resolution)

    @classmethod
    def from_mesh(cls, uv: np.ndarray, faces: np.ndarray, vertices: np.ndarray, head_faces: np.ndarray,
                  resolution: int) -> TexelTable:
        """uv [F, 3, 2] per-corner UVs in [0, 1], faces [F, 3], rest vertices [V, 3], head_faces [F] bool."""
        face_idx, bary = rasterize_uv(uv, resolution)
        rows, cols = np.nonzero(face_idx >= 0)
        face = face_idx[rows, cols]
        f, v = faces, vertices
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        count = np.bincount(face, minlength=len(f))
        return cls(resolution, torch.as_tensor(rows), torch.as_tensor(cols), torch.as_tensor(face),
                   torch.as_tensor(bary[rows, cols]), torch.as_tensor(head_faces[face]),
                   torch.as_tensor(area[face] / np.maximum(count[face], 1), dtype=torch.float32))


def vertex_normals_t(vertices: Tensor, faces: Tensor) -> Tensor:
    """vertices [B, V, 3], faces [F, 3] -> unit area-weighted vertex normals [B, V, 3] (differentiable)."""
    tri = vertices[:, faces]
    fn = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    n = torch.zeros_like(vertices).index_add_(1, faces.reshape(-1), fn.repeat_interleave(3, dim=1))
    return F.normalize(n, dim=-1, eps=1e-12)


def texel_geometry(vertices: Tensor, faces: Tensor, table: TexelTable) -> tuple[Tensor, Tensor, Tensor]:
    """Posed vertices [B, V, 3] -> per texel (position [B, N, 3], normal [B, N, 3], rotation quat wxyz [B, N, 4])."""
    tri = vertices[:, faces[table.face]]  # [B, N, 3, 3]
    pos = (table.bary[None, :, :, None] * tri).sum(2)
    vn = vertex_normals_t(vertices, faces)[:, faces[table.face]]
    n = F.normalize((table.bary[None, :, :, None] * vn).sum(2), dim=-1, eps=1e-12)
    t = tri[:, :, 1] - tri[:, :, 0]
    t = F.normalize(t - (t * n).sum(-1, keepdim=True) * n, dim=-1, eps=1e-12)
    b = torch.cross(n, t, dim=-1)
    R = torch.stack([t, b, n], dim=-1)  # columns: tangent, bitangent, normal
    q = roma.rotmat_to_unitquat(R)  # (x, y, z, w)
    return pos, n, torch.cat([q[..., 3:], q[..., :3]], dim=-1)


def normal_map(normals: Tensor, table: TexelTable) -> Tensor:
    """Per-texel normals [B, N, 3] -> UV normal map [B, 3, R, R] (zero where no triangle)."""
    B, R = normals.shape[0], table.resolution
    out = normals.new_zeros(B, 3, R * R)
    out[:, :, table.rows * R + table.cols] = normals.transpose(1, 2)
    return out.reshape(B, 3, R, R)


def normal_map_np(
    normals: np.ndarray,  # [N, 3] float32, per texel
    flat: np.ndarray,  # [N] int64, row · R + col of each texel
    resolution: int,
) -> np.ndarray:  # [1, 3, R, R] float32
    """``normal_map`` for one frame in numpy, for inference (torch's indexed assignment into the [3, R²] map is
    ~50× slower)."""
    out = np.zeros((3, resolution * resolution), np.float32)
    out[:, flat] = normals.T
    return out.reshape(1, 3, resolution, resolution)


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of (w, x, y, z) quaternions [..., 4]."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


# ----------------------------------------------------------------------------- the UNet (supplementary)
def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class UNet(nn.Module):
    """Input conv 64; down 128, 256, 512, 512 (2×2 max-pool + two conv blocks); up 256, 128, 64, 64
    (bilinear ×2 + skip + two conv blocks); output conv 59. ``width`` scales every channel count."""

    def __init__(self, in_channels: int, out_channels: int = OUT_CHANNELS, width: float = 1.0):
        super().__init__()
        c = lambda n: max(4, round(n * width))  # noqa: E731
        self.inc = _block(in_channels, c(64))
        downs = [c(64), c(128), c(256), c(512), c(512)]
        self.down = nn.ModuleList(nn.Sequential(nn.MaxPool2d(2), _block(downs[i], downs[i + 1]),
                                                _block(downs[i + 1], downs[i + 1])) for i in range(4))
        ups = [c(256), c(128), c(64), c(64)]
        prev = downs[4]
        self.up = nn.ModuleList()
        for i, skip in enumerate(reversed(downs[:4])):
            self.up.append(nn.Sequential(_block(prev + skip, ups[i]), _block(ups[i], ups[i])))
            prev = ups[i]
        self.outc = nn.Conv2d(prev, out_channels, 1)

    def forward(self, x: Tensor) -> Tensor:  # [B, Cin, R, R] -> [B, Cout, R, R]
        skips = [self.inc(x)]
        for d in self.down:
            skips.append(d(skips[-1]))
        h = skips.pop()
        for u in self.up:
            s = skips.pop()
            h = F.interpolate(h, size=s.shape[-2:], mode="bilinear", align_corners=False)
            h = u(torch.cat([h, s], dim=1))
        return self.outc(h)


class GaussianPredictorNet(nn.Module):
    """F_C-UNet(n, x0): UV normal map [B, 3, R, R] and root position [B, 3] -> raw 59-channel maps."""

    def __init__(self, cfg: GaussianConfig):
        super().__init__()
        self.cfg = cfg
        self.unet = UNet(3 + 3, OUT_CHANNELS, cfg.width)
        with torch.no_grad():  # start from small offsets, neutral colour, texel-sized, mostly opaque splats
            self.unet.outc.weight.mul_(0.01)
            self.unet.outc.bias.zero_()
        R = cfg.uv_resolution
        self.base = nn.Parameter(torch.zeros(1, OUT_CHANNELS, R, R)) if cfg.base_map else None

    def forward(self, normals: Tensor, root: Tensor) -> Tensor:
        R = normals.shape[-1]
        x = torch.cat([normals, root[:, :, None, None].expand(-1, -1, R, R)], dim=1)
        out = self.unet(x)
        return out if self.base is None else out + self.base


def root_position(
    theta: np.ndarray | Tensor,  # [..., 54]
    char: Character,
) -> np.ndarray:  # [..., 3]
    """The UNet's root input x0: the skeleton root's world position (θ's translation + the rest root)."""
    t = np.asarray(theta, dtype=np.float32)[..., :3]
    return t + char.joint_centers[0].numpy().astype(np.float32)


def assemble(raw: Tensor, table: TexelTable, pos: Tensor, quat: Tensor, cfg: GaussianConfig) -> dict[str, Tensor]:
    """Raw UNet maps [B, 59, R, R] + texel geometry -> Gaussians (means, quats, scales, opacities, sh) [B, N, ...]."""
    R = table.resolution
    g = raw.reshape(raw.shape[0], OUT_CHANNELS, R * R)[:, :, table.rows * R + table.cols].transpose(1, 2)  # [B,N,59]
    base = torch.sqrt(table.texel_area).to(g)[None, :, None] * SCALE_UNIT
    if cfg.texture_only:  # a dynamic texture: colour only, view-independent, on the surface
        sh = torch.cat([g[..., 7:10, None].transpose(-1, -2), torch.zeros(*g.shape[:2], 15, 3, dtype=g.dtype)], 2)
        scales = base * torch.tensor([1.0, 1.0, 0.2], dtype=g.dtype)
        return {"means": pos, "quats": quat, "scales": scales.expand(*g.shape[:2], 3),
                "opacities": torch.full(g.shape[:2], 0.99, dtype=g.dtype), "sh": sh}
    dx = torch.tanh(g[..., 0:3]) * cfg.max_offset_m
    dq = F.normalize(g[..., 3:7] + torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=g.dtype), dim=-1)
    sh = g[..., 7:55].reshape(*g.shape[:2], 16, 3)
    # tangential scales stay at least half a texel spacing (base·e^-0.2 ≈ 0.49·√area): neighbouring splats then
    # tile the surface at any image resolution instead of relying on the 0.3 px² screen-space low-pass, which
    # fills the gaps at the training resolution only (at higher resolutions the body turned partly transparent);
    # the normal axis may be thin (a surfel)
    lo = torch.tensor(LOG_SCALE_MIN, dtype=g.dtype)
    scales = base * torch.exp(torch.minimum(torch.maximum(g[..., 55:58], lo), torch.tensor(LOG_SCALE_MAX, dtype=g.dtype)))
    # opacity ≥ 0.7: skin and cloth are opaque; free opacities drifted to ~0.25 at the training resolution
    # (many splats per pixel blend), which leaves the body see-through in finer views
    opac = OPACITY_MIN + (1 - OPACITY_MIN) * torch.sigmoid(g[..., 58] + OPACITY_BIAS)
    return {"means": pos + dx, "quats": quat_mul(quat, dq), "scales": scales, "opacities": opac, "sh": sh}


# ----------------------------------------------------------------------------- inference
class GaussianPredictor:
    """Runs the exported GaussianPredictor UNet (ONNX) for one avatar and renders its Gaussians."""

    def __init__(self, char: Character, model_path: str | Path, threads: int = 1):
        import json

        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(model_path), opts, providers=_providers(ort))
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ArtifactError(f"cannot load the GaussianPredictor {model_path}: {exc}") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        self.cfg = GaussianConfig.from_dict(json.loads(meta.get("config", "{}")))
        self.char = char
        self.table = t = TexelTable.build(char, self.cfg.uv_resolution)
        self.faces = char.template.faces
        # the per-frame texel geometry and assembly run as numba kernels (texel_kernels): their fixed inputs, once
        self._faces = np.ascontiguousarray(self.faces.numpy())
        self._corners = np.ascontiguousarray(self.faces[t.face].numpy())
        self._bary = np.ascontiguousarray(t.bary.numpy(), dtype=np.float32)
        self._flat = np.ascontiguousarray((t.rows * t.resolution + t.cols).numpy())
        self._base = np.ascontiguousarray(np.sqrt(t.texel_area.numpy()) * SCALE_UNIT, dtype=np.float32)

    @classmethod
    def from_bundle(cls, bundle, threads: int = 1, preset: str = "quality") -> GaussianPredictor:
        """The bundle's GaussianPredictor; the ``realtime`` preset runs its int8 model (``INT8_COMPONENT``) when the
        bundle has one quantized from the current float model."""
        if preset not in ("realtime", "quality"):
            raise InvalidInputError(f"preset must be realtime or quality, got {preset!r}")
        return cls(bundle.character(), bundle.path(int8_component(bundle.manifest) if preset == "realtime"
                                                   else "gaussian_predictor"), threads)

    def inputs(self, vertices: np.ndarray, root: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """vertices [V, 3] posed mesh, root [3] -> (the UNet's inputs by name, texel positions [N, 3], rotations
        [N, 4])."""
        v = torch.as_tensor(np.asarray(vertices, dtype=np.float32))[None]
        if v.shape[1:] != self.char.template.vertices.shape or not torch.isfinite(v).all():
            raise InvalidInputError(f"mesh must be [{self.char.num_vertices}, 3] finite vertices")
        verts = v[0].numpy()
        pos, n, q = texel_frames(verts, vertex_normals(verts, self._faces), self._corners, self._bary)
        nm = normal_map_np(n, self._flat, self.table.resolution)
        return {"normals": nm, "root": np.asarray(root, np.float32).reshape(1, 3)}, pos, q

    def predict(self, vertices: np.ndarray, root: np.ndarray) -> dict[str, Tensor]:
        """vertices [V, 3] posed mesh (M or M'), root [3] -> one frame's Gaussians."""
        feed, pos, q = self.inputs(vertices, root)
        raw = self.session.run(None, feed)[0]
        if self.cfg.texture_only:
            g = assemble(torch.from_numpy(raw), self.table, torch.from_numpy(pos)[None], torch.from_numpy(q)[None],
                         self.cfg)
            return {k: val[0] for k, val in g.items()}
        maps = np.ascontiguousarray(raw[0].reshape(OUT_CHANNELS, -1))
        out = gaussians_from_maps(maps, self._flat, self._base, pos, q, float(self.cfg.max_offset_m))
        return dict(zip(("means", "quats", "scales", "opacities", "sh"), map(torch.from_numpy, out), strict=True))


def int8_component(manifest: dict) -> str:
    """The component the realtime preset runs: ``INT8_COMPONENT`` when it was quantized from the registered float
    model (its ``source_sha256``), else ``gaussian_predictor`` (a re-exported float model makes it stale)."""
    comps = manifest.get("components", {})
    q, f = comps.get(INT8_COMPONENT), comps.get("gaussian_predictor")
    return INT8_COMPONENT if q and f and q.get("source_sha256") == f.get("sha256") else "gaussian_predictor"


def quantize_onnx(src: Path, dst: Path, feeds, float_nodes: tuple[str, ...] = FLOAT_NODES) -> Path:
    """Static int8 quantisation (QDQ, per-channel weights, ONNX Runtime) of an exported GaussianPredictor's
    convolutions but ``float_nodes``, calibrated (min/max) on ``feeds``, an iterable of its input dicts
    (``GaussianPredictor.inputs``). Adds and the resize stay in float; the metadata (its config) is kept."""
    import tempfile

    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(feeds)

        def get_next(self):
            return next(self.it, None)

    dst.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre))
        quantize_static(str(pre), str(dst), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        reduce_range=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, op_types_to_quantize=["Conv"],
                        nodes_to_exclude=list(float_nodes))
    model, source = onnx.load(str(dst)), onnx.load(str(src))
    for prop in source.metadata_props:  # the GaussianConfig (uv resolution, offsets' range) travels along
        model.metadata_props.add(key=prop.key, value=prop.value)
    onnx.save(model, str(dst))
    return dst


def without_head(g: dict[str, Tensor], table: TexelTable) -> dict[str, Tensor]:
    """One frame's Gaussians [N, ...] without the head texels' (for a camera inside the head)."""
    keep = ~table.is_head
    return {k: v[keep] for k, v in g.items()}


def _providers(ort) -> list[str]:
    avail = ort.get_available_providers()
    return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in avail]


def render_gaussians(g: dict[str, Tensor], camera, background=(0.0, 0.0, 0.0)) -> tuple[Tensor, Tensor]:
    """One frame's Gaussians into an egoavatar Camera -> (rgb [H, W, 3] in [0, 1], alpha [H, W])."""
    return render_gaussians_views(g, [camera], background)[0]


def render_gaussians_views(g: dict[str, Tensor], cameras: list, background=(0.0, 0.0, 0.0)) -> list[tuple[Tensor, Tensor]]:
    """One frame's Gaussians into several Cameras -> [(rgb [H, W, 3], alpha [H, W])] in their order; cameras of the
    same model, size and distortion share one rasterisation (its checks, projection set-up and tiling loop run
    once; the images are those of one camera at a time)."""
    groups: dict[tuple, list[int]] = {}
    for i, cam in enumerate(cameras):
        groups.setdefault((cam.model, cam.width, cam.height, tuple(np.asarray(cam.D).ravel()) if
                           cam.model == "opencv_fisheye" else ()), []).append(i)
    out: list = [None] * len(cameras)
    for (cam_model, width, height, D), idx in groups.items():
        K = torch.stack([torch.tensor(cameras[i].K, dtype=torch.float32) for i in idx])
        K[:, 0, 2] += 0.5  # OpenCV pixel centres -> gsplat's
        K[:, 1, 2] += 0.5
        model = "fisheye" if cam_model == "opencv_fisheye" else "pinhole"
        radial = torch.tensor(D, dtype=torch.float32)[None].expand(len(idx), -1) if model == "fisheye" else None
        colors, alphas, _ = rasterization(
            g["means"], g["quats"], g["scales"], g["opacities"], g["sh"],
            torch.stack([torch.tensor(cameras[i].world_to_camera, dtype=torch.float32) for i in idx]), K, width, height,
            sh_degree=SH_DEGREE, camera_model=model, radial_coeffs=radial,
            backgrounds=torch.tensor(background, dtype=torch.float32)[None].expand(len(idx), -1))
        # in numpy where no gradient is wanted: torch's element-wise ops wake its thread pool, which competes with
        # the other stages for the cores
        if colors.device.type == "cpu" and not colors.requires_grad:
            colors = torch.from_numpy(np.clip(colors.numpy(), 0.0, 1.0))
        else:
            colors = colors.clamp(0, 1)
        for k, i in enumerate(idx):
            out[i] = (colors[k], alphas[k, ..., 0])
    return out


def export_onnx(net: GaussianPredictorNet, path: Path) -> Path:
    import json

    import onnx

    net = net.eval()
    R = net.cfg.uv_resolution
    args = (torch.zeros(1, 3, R, R), torch.zeros(1, 3))
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(net, args, str(path), input_names=["normals", "root"], output_names=["raw"], opset_version=17,
                      dynamo=False)
    model = onnx.load(str(path))
    entry = model.metadata_props.add()
    entry.key, entry.value = "config", json.dumps(asdict(net.cfg))
    onnx.save(model, str(path))
    return path
