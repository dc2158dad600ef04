"""EgoPoseDetector (paper §4.1, supp. "Training of the EgoPoseDetector"): one fisheye frame -> 25 joints.

Network. FisheyeViT (EgoWholeMocap) runs a ViT-B over fisheye patches; on this project's CPU budget
(≤ 15 ms per 256² frame on one core, ≤ 90 min of 2-core pretraining on a few thousand rendered
frames) we keep its idea, patches -> tokens -> global attention -> pixel-aligned heatmaps, in a
hierarchical hybrid: a 4×4 patch embedding and 2×2 patch merging (Swin-like) with dense residual
convolutions at 1/4 and 1/8, two transformer blocks with convolutional position encoding over the
1/16 tokens (16×16 at 256²), and a light FPN decoder back to 1/4. Convolutions at the fine levels
give locality for free, which a plain ViT learns only from far more data than we can render; dense
rather than depthwise convolutions because their backward pass is several times faster on CPU.

Pixel-aligned 3D heatmap head. Per joint j: a 2D heatmap H_j and a distance map R_j at 1/4 of the
input. p_j = softmax(H_j) over pixels; soft-argmax (u_j, v_j) = Σ p_j · pixel and distance
d_j = Σ p_j · R_j (metres along the ray). The fisheye ray of every heatmap pixel is a fixed
function of the crop camera's intrinsics, so a ray map [3, h, w] is precomputed once; the ray at
(u_j, v_j) is its bilinear interpolation (renormalised) and joint_j = d_j · ray in camera
coordinates (OpenCV: x right, y down, z forward, metres). Confidence = the softmax mass in the 3×3
window around the peak. The silhouette (body without headset) comes out at 1/2 of the input.

Crop. Like EgoWholeMocap (1280×1024 -> the central 1024×1024 -> 256×256), the frame is cut to a
square of side ``crop_fraction × height`` centred on the principal point and resized to
``size × size``. With the window's first pixel (x0, y0) and s = size / side, OpenCV pixel
coordinates map as u_crop = s · (u − x0 + ½) − ½ (same for v), so the crop camera has
K_crop = [[s·fx, 0, s·(cx − x0 + ½) − ½], [0, s·fy, s·(cy − y0 + ½) − ½], [0, 0, 1]] and the same
fisheye D. ``CropSpec`` holds this mapping; the ONNX file stores K_crop, D and the crop fraction
and ``EgoPoseDetector`` refuses a camera whose crop camera differs from it.

Flip test. The crop camera's principal point is the crop's centre, so mirroring the crop
horizontally is exactly the image of the mirrored person doing the mirrored motion (x negated,
left and right swapped) — the training's mirroring augmentation relies on the same fact. At
inference ``EgoPoseDetector`` (``flip_test``, default on) runs the crop and its mirror as one batch
of two and averages the second's outputs, mirrored back, with the first's (``merge_flipped``):
on the session-7 S1 detector, test MPJPE 10.15 → 9.94 cm and silhouette IoU 0.845 → 0.851, for
about twice the network time (docs/BENCHMARKS.md). The merged detector is exactly mirror-equivariant.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from egoavatar.cameras import Camera, transform, unproject_fisheye_np
from egoavatar.character.skeleton import KEYPOINT_MIRROR, KEYPOINT_NAMES
from egoavatar.errors import InvalidInputError
from egoavatar.onnx_model import load_onnx_model
from egoavatar.paths import assets_dir

NUM_JOINTS = len(KEYPOINT_NAMES)  # 25: 15 mo2cap2 body joints + 10 finger roots
INPUT_SIZE = 256
HEATMAP_STRIDE = 4
SILHOUETTE_STRIDE = 2
CROP_FRACTION = 1.0  # crop side / image height (EgoWholeMocap: 1024 of 1024)
DIST_MEAN_M, DIST_STD_M = 0.9, 0.4  # distance-map parameterisation: d = mean + std · raw
META_KEY = "egoavatar.pose_detector"
GENERIC_MODEL = "pose_detector_generic"  # under assets/models/: .onnx (inference) + .safetensors (fine-tuning)
FORMAT_VERSION = 1
OUTPUT_NAMES = ("joints_cam", "confidence", "silhouette", "uv", "distance")
IMAGE_MEAN = (0.45, 0.45, 0.45)
IMAGE_STD = (0.25, 0.25, 0.25)


# ----------------------------------------------------------------------------- crop geometry
@dataclass(frozen=True)
class CropSpec:
    """The square window of an ego image that feeds the network, and its pixel mapping."""

    x0: int  # first column of the window in the original image
    y0: int  # first row
    side: int  # window side in original pixels
    size: int  # network input side

    @property
    def scale(self) -> float:
        return self.size / self.side

    @classmethod
    def for_camera(cls, camera: Camera, size: int = INPUT_SIZE, crop_fraction: float = CROP_FRACTION) -> CropSpec:
        """The window centred on the principal point with side crop_fraction × height."""
        side = max(1, round(crop_fraction * camera.height))
        cx, cy = camera.K[0, 2], camera.K[1, 2]
        return cls(round(cx + 0.5 - side / 2), round(cy + 0.5 - side / 2), side, size)

    def to_crop(self, uv: np.ndarray) -> np.ndarray:
        """[..., 2] original pixels -> [..., 2] crop pixels."""
        return self.scale * (np.asarray(uv, dtype=np.float64) - [self.x0, self.y0] + 0.5) - 0.5

    def to_original(self, uv: np.ndarray) -> np.ndarray:
        """[..., 2] crop pixels -> [..., 2] original pixels."""
        return (np.asarray(uv, dtype=np.float64) + 0.5) / self.scale + [self.x0, self.y0] - 0.5

    def crop_camera(self, camera: Camera) -> Camera:
        """The camera whose image is the crop (same pose and distortion)."""
        K = camera.K.copy()
        s = self.scale
        K[0, :2] *= s
        K[1, :2] *= s
        K[0, 2] = s * (camera.K[0, 2] - self.x0 + 0.5) - 0.5
        K[1, 2] = s * (camera.K[1, 2] - self.y0 + 0.5) - 0.5
        return Camera("ego_crop", camera.model, self.size, self.size, K, camera.world_to_camera, camera.D,
                      camera.fov_deg)

    def crop(self, image: np.ndarray, interpolation: int | None = None) -> np.ndarray:
        """[H, W, ...] original -> [size, size, ...] (zero outside the image)."""
        h, w = image.shape[:2]
        win = np.zeros((self.side, self.side, *image.shape[2:]), dtype=image.dtype)
        xa, ya, xb, yb = max(self.x0, 0), max(self.y0, 0), min(self.x0 + self.side, w), min(self.y0 + self.side, h)
        if xb > xa and yb > ya:
            win[ya - self.y0:yb - self.y0, xa - self.x0:xb - self.x0] = image[ya:yb, xa:xb]
        if self.side == self.size:
            return win
        if interpolation is None:
            interpolation = cv2.INTER_AREA if self.side > self.size else cv2.INTER_LINEAR
        out = cv2.resize(win, (self.size, self.size), interpolation=interpolation)
        return out.reshape(self.size, self.size, *image.shape[2:])

    def uncrop(self, crop_map: np.ndarray, width: int, height: int) -> np.ndarray:
        """[h, w] map over the crop (any resolution) -> [height, width] over the original (0 outside)."""
        m = np.asarray(crop_map, dtype=np.float32)
        k = self.side / m.shape[1]  # original pixels per map pixel
        A = np.array([[k, 0.0, self.x0 - 0.5 + 0.5 * k], [0.0, self.side / m.shape[0], 0.0]])
        A[1, 2] = self.y0 - 0.5 + 0.5 * A[1, 1]
        return cv2.warpAffine(m, A, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0.0)


def ray_map(
    crop_camera: Camera, stride: int = HEATMAP_STRIDE,
) -> np.ndarray:  # [3, size/stride, size/stride] unit rays (camera frame) at the map's pixel centres
    """The fisheye ray through every pixel centre of a 1/stride map over the crop."""
    n = crop_camera.width // stride
    c = (np.arange(n) + 0.5) * stride - 0.5  # crop pixel of map pixel i's centre
    u, v = np.meshgrid(c, c)
    rays = unproject_fisheye_np(np.stack([u, v], -1), crop_camera.K, crop_camera.D)
    return rays.transpose(2, 0, 1).astype(np.float32)


def camera_to_world_points(
    points_cam: np.ndarray, camera_to_world: np.ndarray,  # [..., J, 3], [4, 4] or [..., 4, 4]
) -> np.ndarray:  # [..., J, 3]
    """Points in the ego camera frame -> world, by the (tracked) camera-to-world pose."""
    c2w = np.asarray(camera_to_world, dtype=np.float64)
    if c2w.shape[-2:] != (4, 4) or not np.isfinite(c2w).all():
        raise InvalidInputError(f"camera_to_world must be a finite [..., 4, 4], got {c2w.shape}")
    p = np.asarray(points_cam, dtype=np.float64)
    return transform(torch.from_numpy(c2w), torch.from_numpy(p)).numpy()


# ----------------------------------------------------------------------------- differentiable pieces
def soft_argmax_2d(
    logits: Tensor,  # [B, J, H, W]
) -> tuple[Tensor, Tensor]:  # xy [B, J, 2] in map pixels (centre of pixel (0, 0) = (0, 0)), prob [B, J, H, W]
    """Spatial softmax and its expected pixel position."""
    B, J, H, W = logits.shape
    prob = torch.softmax(logits.reshape(B, J, H * W), dim=-1).reshape(B, J, H, W)
    xs = torch.arange(W, dtype=logits.dtype, device=logits.device)
    ys = torch.arange(H, dtype=logits.dtype, device=logits.device)
    x = (prob.sum(dim=2) * xs).sum(dim=-1)
    y = (prob.sum(dim=3) * ys).sum(dim=-1)
    return torch.stack([x, y], dim=-1), prob


def peak_mass(
    prob: Tensor,  # [B, J, H, W] spatial softmax
) -> Tensor:  # [B, J] in [0, 1]
    """Probability mass in the 3×3 window around the most probable pixel."""
    window = F.avg_pool2d(prob, 3, stride=1, padding=1, count_include_pad=True) * 9.0
    return window.flatten(2).amax(dim=-1)


def sample_rays(
    rays: Tensor, xy: Tensor,  # [3, H, W] unit rays, [B, J, 2] map pixels
) -> Tensor:  # [B, J, 3] unit rays at xy (bilinear, renormalised)
    """Bilinear interpolation of the ray map at sub-pixel positions."""
    B, J = xy.shape[:2]
    H, W = rays.shape[-2:]
    size = torch.tensor([W, H], dtype=xy.dtype, device=xy.device)
    grid = ((2.0 * xy + 1.0) / size - 1.0).reshape(B, J, 1, 2)
    r = F.grid_sample(rays.unsqueeze(0).expand(B, -1, -1, -1), grid, mode="bilinear", padding_mode="border",
                      align_corners=False)  # [B, 3, J, 1]
    r = r.squeeze(-1).transpose(1, 2)
    return r / r.norm(dim=-1, keepdim=True).clamp_min(1e-6)


# ----------------------------------------------------------------------------- the network
def _conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1, act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout)]
    if act:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def _patchify(cin: int, cout: int, k: int) -> nn.Sequential:
    """Non-overlapping k×k patch embedding / merging (stride k)."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, k, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _ResBlock(nn.Module):
    """Two 3×3 convolutions with a skip (dense convolutions train far faster on CPU than depthwise ones)."""

    def __init__(self, c: int):
        super().__init__()
        self.a = _conv_bn(c, c)
        self.b = _conv_bn(c, c, act=False)

    def forward(self, x: Tensor) -> Tensor:  # [B, C, H, W] -> [B, C, H, W]
        return F.relu(x + self.b(self.a(x)))


class _TransformerBlock(nn.Module):
    """Pre-norm transformer block over a token grid, with a depthwise-conv position encoding."""

    def __init__(self, dim: int, heads: int = 4, mlp_ratio: int = 2):
        super().__init__()
        self.heads = heads
        self.pos = nn.Conv2d(dim, dim, 3, 1, 1, groups=dim)
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))

    def forward(self, x: Tensor) -> Tensor:  # [B, C, H, W] -> [B, C, H, W]
        B, C, H, W = x.shape
        x = x + self.pos(x)
        t = x.flatten(2).transpose(1, 2)  # [B, N, C]
        q, k, v = self.qkv(self.norm1(t)).reshape(B, H * W, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        att = torch.softmax((q @ k.transpose(-1, -2)) * (C // self.heads) ** -0.5, dim=-1)
        t = t + self.proj((att @ v).transpose(1, 2).reshape(B, H * W, C))
        t = t + self.mlp(self.norm2(t))
        return t.transpose(1, 2).reshape(B, C, H, W)


@dataclass(frozen=True)
class NetConfig:
    """Widths of the network (the default's speed: docs/BENCHMARKS.md, EgoPoseDetector)."""

    size: int = INPUT_SIZE
    widths: tuple[int, int, int] = (32, 64, 128)  # at strides 4, 8, 16
    blocks: tuple[int, int] = (1, 2)  # residual blocks at strides 4 and 8
    transformer_layers: int = 2
    heads: int = 4
    decoder: int = 32  # decoder width at strides 8 and 4


class PoseNet(nn.Module):
    """Hybrid conv-transformer with a pixel-aligned 3D heatmap head, lifted through a fisheye ray map."""

    def __init__(self, crop_camera: Camera, cfg: NetConfig = NetConfig()):
        super().__init__()
        if crop_camera.width != cfg.size or crop_camera.height != cfg.size:
            raise InvalidInputError(f"crop camera is {crop_camera.width}×{crop_camera.height}, network input {cfg.size}²")
        if cfg.size % 16:
            raise InvalidInputError(f"input size must be a multiple of 16, got {cfg.size}")
        self.cfg = cfg
        w4, w8, w16 = cfg.widths
        d = cfg.decoder
        self.register_buffer("mean", torch.tensor(IMAGE_MEAN).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGE_STD).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("rays", torch.from_numpy(ray_map(crop_camera, HEATMAP_STRIDE)), persistent=False)
        self.stem = nn.Sequential(_patchify(3, w4, 4), *[_ResBlock(w4) for _ in range(cfg.blocks[0])])  # 1/4
        self.stage8 = nn.Sequential(_patchify(w4, w8, 2), *[_ResBlock(w8) for _ in range(cfg.blocks[1])])  # 1/8
        self.embed = _patchify(w8, w16, 2)  # 1/16 tokens
        self.tokens = nn.Sequential(*[_TransformerBlock(w16, cfg.heads) for _ in range(cfg.transformer_layers)])
        self.lat16 = _conv_bn(w16, d, 1)
        self.lat8 = _conv_bn(w8, d, 1)
        self.fuse8 = _conv_bn(d, d)
        self.lat4 = _conv_bn(w4, d, 1)
        self.fuse4 = _conv_bn(d, d)
        self.head = nn.Conv2d(d, 2 * NUM_JOINTS, 1)
        self.sil = nn.Conv2d(d, (HEATMAP_STRIDE // SILHOUETTE_STRIDE) ** 2, 1)  # sub-pixel to 1/2

    def features(self, image: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """image [B, 3, S, S] RGB in [0, 1] -> heatmap logits [B, J, S/4, S/4], distance maps (m), silhouette logits [B, 1, S/2, S/2]."""
        x = (image - self.mean) / self.std
        f4 = self.stem(x)
        f8 = self.stage8(f4)
        f16 = self.tokens(self.embed(f8))
        y = F.interpolate(self.lat16(f16), scale_factor=2.0, mode="bilinear", align_corners=False) + self.lat8(f8)
        y = self.fuse8(y)
        y = F.interpolate(y, scale_factor=2.0, mode="bilinear", align_corners=False) + self.lat4(f4)
        y = self.fuse4(y)
        out = self.head(y)
        hm, dist = out[:, :NUM_JOINTS], DIST_MEAN_M + DIST_STD_M * out[:, NUM_JOINTS:]
        return hm, dist, F.pixel_shuffle(self.sil(y), HEATMAP_STRIDE // SILHOUETTE_STRIDE)

    def decode(self, hm: Tensor, dist: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """-> joints_cam [B, J, 3] (m), confidence [B, J], uv [B, J, 2] (crop px), distance [B, J] (m)."""
        xy, prob = soft_argmax_2d(hm)
        distance = (prob * dist).flatten(2).sum(dim=-1)
        joints = sample_rays(self.rays, xy) * distance.unsqueeze(-1)
        uv = (xy + 0.5) * HEATMAP_STRIDE - 0.5
        return joints, peak_mass(prob), uv, distance

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """image [B, 3, S, S] in [0, 1] -> joints_cam [B,J,3], confidence [B,J], silhouette [B,1,S/2,S/2] in [0,1], uv [B,J,2], distance [B,J]."""
        hm, dist, sil = self.features(image)
        joints, conf, uv, distance = self.decode(hm, dist)
        return joints, conf, torch.sigmoid(sil), uv, distance


def model_metadata(crop_camera: Camera, cfg: NetConfig, crop_fraction: float, extra: dict | None = None) -> dict:
    """What an exported model needs at inference: its crop camera and input geometry."""
    return {"format_version": FORMAT_VERSION, "size": cfg.size, "crop_fraction": crop_fraction,
            "heatmap_stride": HEATMAP_STRIDE, "silhouette_stride": SILHOUETTE_STRIDE,
            "K_crop": crop_camera.K.tolist(), "D": crop_camera.D.tolist(), "fov_deg": crop_camera.fov_deg,
            "joint_names": list(KEYPOINT_NAMES), "net": {"widths": list(cfg.widths), "blocks": list(cfg.blocks),
                                                         "transformer_layers": cfg.transformer_layers,
                                                         "heads": cfg.heads, "decoder": cfg.decoder},
            **(extra or {})}


# ----------------------------------------------------------------------------- inference
def merge_flipped(
    out: dict[str, np.ndarray], size: int,  # outputs of a batch [2B]: B crops, then the same B mirrored
) -> dict[str, np.ndarray]:  # outputs of the B crops (the mean of each and its mirror's, mirrored back)
    """Flip-test merge: the mirrored half's outputs taken back through the mirror (x -> −x, u -> S − 1 − u, left and
    right joints swapped, silhouette flipped) and averaged with the first half's."""
    B = len(out["joints_cam"]) // 2
    perm = np.asarray(KEYPOINT_MIRROR)
    a = {k: v[:B] for k, v in out.items()}
    m = {k: v[B:2 * B] for k, v in out.items()}
    joints = m["joints_cam"][:, perm] * np.array([-1.0, 1.0, 1.0], dtype=np.float32)
    uv = m["uv"][:, perm].copy()
    uv[..., 0] = (size - 1) - uv[..., 0]
    back = {"joints_cam": joints, "confidence": m["confidence"][:, perm], "silhouette": m["silhouette"][..., ::-1],
            "uv": uv, "distance": m["distance"][:, perm]}
    return {k: (0.5 * (a[k] + back[k])).astype(a[k].dtype) for k in OUTPUT_NAMES}


def mirror_is_exact(crop_camera: Camera, tol_px: float = 1e-3) -> bool:
    """A horizontal flip of the crop is the mirrored world (x -> −x) only when cx is the crop's centre (and, for the
    training's in-plane rotations about the principal point, fx = fy): the condition of mirroring and flip test."""
    K = crop_camera.K
    return bool(abs(K[0, 2] - (crop_camera.width - 1) / 2) < tol_px and abs(K[0, 0] - K[1, 1]) < tol_px
                and K[0, 1] == 0)


@dataclass
class Detections:
    """One frame's detections."""

    joints_cam: np.ndarray  # [25, 3] ego camera frame, metres
    confidence: np.ndarray  # [25] heatmap peak mass in [0, 1]
    silhouette: np.ndarray  # [H, W] float in [0, 1] at the ego image resolution
    joints_world: np.ndarray  # [25, 3] world, metres (= joints_cam when no pose was given)
    uv: np.ndarray  # [25, 2] joint pixels in the original ego image
    ms: float  # network time (both halves of the flip test when it is on)


def _check_image(image: np.ndarray, camera: Camera) -> None:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise InvalidInputError(f"image must be a uint8 numpy array, got {getattr(image, 'dtype', type(image))}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise InvalidInputError(f"image must be [H, W, 3] RGB, got {image.shape}")
    if image.shape[:2] != (camera.height, camera.width):
        raise InvalidInputError(f"image is {image.shape[1]}×{image.shape[0]}, the ego camera {camera.width}×{camera.height}")


class EgoPoseDetector:
    """Runs an exported EgoPoseDetector (ONNX) with onnxruntime: CPU, or CUDA when available."""

    def __init__(self, model_path: str | Path, threads: int = 1, providers: list[str] | None = None,
                 flip_test: bool | None = None):
        """``flip_test``: None runs the model as it was made to run (with the flip test, unless it was distilled
        from its flip test into one pass: ``"flip_test": false`` in its metadata)."""
        self.session, self.meta = load_onnx_model(model_path, "pose detector", META_KEY, FORMAT_VERSION, threads,
                                                  providers)
        self.size = int(self.meta["size"])
        self.input_name = self.session.get_inputs()[0].name
        self.K_crop = np.array(self.meta["K_crop"])
        self.D = np.array(self.meta["D"])
        # the flip test needs a crop camera that mirroring maps onto itself (every model this project trains has one)
        crop = Camera("ego_crop", "opencv_fisheye", self.size, self.size, self.K_crop, np.eye(4), self.D)
        self.flip_test = bool(self.meta.get("flip_test", True) if flip_test is None else flip_test) \
            and mirror_is_exact(crop)

    def crop_spec(self, camera: Camera) -> CropSpec:
        """The crop of ``camera``'s images this model was trained on (refusing other intrinsics)."""
        if camera.model != "opencv_fisheye":
            raise InvalidInputError(f"the pose detector needs the ego fisheye camera, got a {camera.model} camera")
        spec = CropSpec.for_camera(camera, self.size, float(self.meta["crop_fraction"]))
        K = spec.crop_camera(camera).K
        if not (np.allclose(K, self.K_crop, atol=0.02 * spec.scale + 1e-3) and np.allclose(camera.D, self.D, atol=1e-6)):
            raise InvalidInputError("the ego camera's intrinsics differ from those the pose detector was trained for "
                                    f"(crop K {K.round(3).tolist()} vs {np.round(self.K_crop, 3).tolist()})")
        return spec

    def run(self, batch: np.ndarray) -> dict[str, np.ndarray]:  # [B, 3, S, S] float32 in [0, 1]
        """Raw network outputs by name."""
        outs = self.session.run(None, {self.input_name: np.ascontiguousarray(batch, dtype=np.float32)})
        return dict(zip(OUTPUT_NAMES, outs, strict=True))

    def infer(self, batch: np.ndarray) -> dict[str, np.ndarray]:  # [B, 3, S, S] float32 in [0, 1]
        """Outputs by name, with the flip test when it is on (one network run of 2B frames)."""
        if not self.flip_test:
            return self.run(batch)
        batch = np.asarray(batch, dtype=np.float32)
        return merge_flipped(self.run(np.concatenate([batch, batch[..., ::-1]])), self.size)

    def detect(self, image: np.ndarray, ego_camera: Camera, camera_to_world: np.ndarray | None = None) -> Detections:
        """image [H, W, 3] uint8 RGB of ``ego_camera``; camera_to_world [4, 4] (default: the camera's pose)."""
        _check_image(image, ego_camera)
        spec = self.crop_spec(ego_camera)
        x = spec.crop(image).astype(np.float32).transpose(2, 0, 1)[None] / 255.0
        t0 = time.perf_counter()
        out = self.infer(x)
        ms = (time.perf_counter() - t0) * 1000.0
        joints = out["joints_cam"][0].astype(np.float64)
        if not np.isfinite(joints).all():
            raise InvalidInputError("the pose detector produced non-finite joints for this image")
        sil = np.clip(spec.uncrop(out["silhouette"][0, 0], ego_camera.width, ego_camera.height), 0.0, 1.0)
        c2w = ego_camera.camera_to_world if camera_to_world is None else camera_to_world
        return Detections(joints, out["confidence"][0].astype(np.float64), sil, camera_to_world_points(joints, c2w),
                          spec.to_original(out["uv"][0]), ms)


def generic_model_path(kind: str = ".onnx") -> Path:
    """The shared generic detector under assets/models/ (``.onnx`` to run, ``.safetensors`` to fine-tune)."""
    return assets_dir() / "models" / f"{GENERIC_MODEL}{kind}"
