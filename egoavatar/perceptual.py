"""Perceptual terms that need pretrained networks: the ID-MRF loss, LPIPS and FID.

No pretrained weights can be downloaded here, so each takes a user-supplied file and is off (with a
clear message in the results) without one:

- ID-MRF (the GaussianPredictor's third loss, paper §5 after Wang et al. 2018) on VGG19 features
  (relu3_2, relu4_2): ``VGG19Features.from_file`` reads a torchvision-layout VGG19 state dict
  (``features.N.weight``/``bias``, e.g. torchvision's ``vgg19-dcbb9e9d.pth``).
- LPIPS: a network ``(x, y) -> [B]`` (or ``[B, 1, 1, 1]``) on RGB in [-1, 1], e.g. a scripted or exported
  ``lpips.LPIPS(net="alex")``.
- FID: a feature network ``x [B, 3, 299, 299] RGB in [0, 255] -> [B, D]``, e.g. the
  ``inception-2015-12-05.pt`` TorchScript Inception used by StyleGAN/clean-fid; the distance between the
  Gaussians fitted to the real and the rendered features is the Fréchet distance below.

LPIPS and FID networks load with ``load_network``: ``torch.export`` programs (``.pt2``) or TorchScript.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from egoavatar.errors import ArtifactError, NotFoundError

# torchvision's VGG19 ``features`` up to relu4_2 (conv channels; "M" a 2×2 max-pool)
_VGG19_TO_RELU4_2 = (64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512)
IDMRF_LAYERS = {"relu3_2": 13, "relu4_2": 22}  # indices into ``features``
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class VGG19Features(nn.Module):
    """VGG19's convolutional trunk up to relu4_2 in torchvision's layout; returns the ID-MRF layers' maps."""

    def __init__(self):
        super().__init__()
        layers: list[nn.Module] = []
        c = 3
        for v in _VGG19_TO_RELU4_2:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c, int(v), 3, padding=1), nn.ReLU(inplace=False)]
                c = int(v)
        self.features = nn.Sequential(*layers)  # indices match torchvision's vgg19().features
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1))
        self.requires_grad_(False)

    @classmethod
    def from_file(cls, path: str | Path) -> VGG19Features:
        """Load a torchvision-layout VGG19 state dict (the classifier's keys, if present, are ignored)."""
        path = Path(path)
        if not path.is_file():
            raise NotFoundError(f"no VGG19 weights at {path}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ArtifactError(f"{path} is not a torch state dict: {exc}") from exc
        state = state.get("state_dict", state) if isinstance(state, dict) else state
        net = cls()
        want = net.features.state_dict()
        got = {k.removeprefix("features."): v for k, v in state.items() if k.removeprefix("features.") in want}
        missing = sorted(set(want) - set(got))
        if missing:
            raise ArtifactError(f"{path} is not a torchvision VGG19 state dict: missing {missing[:4]}…")
        bad = [k for k in want if tuple(got[k].shape) != tuple(want[k].shape)]
        if bad:
            raise ArtifactError(f"{path}: shape mismatch at {bad[:4]} (expected VGG19)")
        net.features.load_state_dict(got)
        return net.eval()

    def forward(self, x: Tensor) -> dict[str, Tensor]:  # x [B, 3, H, W] RGB in [0, 1]
        h = (x - self.mean) / self.std
        out, last = {}, max(IDMRF_LAYERS.values())
        for i, layer in enumerate(self.features):
            h = layer(h)
            for name, idx in IDMRF_LAYERS.items():
                if i == idx:
                    out[name] = h
            if i == last:
                break
        return out


def id_mrf(
    gen: Tensor, target: Tensor,  # [B, C, H, W] features of the rendered and the real image
    h: float = 0.5, eps: float = 1e-5,
) -> Tensor:  # [] the implicit-diversity MRF term
    """ID-MRF (Wang et al. 2018): every target feature should have a *distinct* close match among the
    rendered features. Cosine distances d(v, s) between rendered features v and target features s
    (centred on the target mean), relative distances d / (min_v d + eps), contextual similarities
    RS = softmax_v((1 - d_rel) / h); the loss is -log of the mean over s of max_v RS(v, s)."""
    mu = target.mean(dim=(0, 2, 3), keepdim=True)
    g = F.normalize((gen - mu).flatten(2), dim=1)  # [B, C, Ng]
    t = F.normalize((target - mu).flatten(2), dim=1)  # [B, C, Nt]
    dist = 1.0 - torch.bmm(g.transpose(1, 2), t)  # [B, Ng, Nt]
    rel = dist / (dist.min(dim=1, keepdim=True).values + eps)
    rs = torch.softmax((1.0 - rel) / h, dim=1)  # normalised over the rendered features, per target feature
    return -torch.log(rs.max(dim=1).values.mean(dim=1) + eps).mean()


class IDMRFLoss(nn.Module):
    """ID-MRF over VGG19 relu3_2 + relu4_2 on the foreground box of the target, resized to ``size``² (the
    paper crops the foreground and downsamples for memory)."""

    def __init__(self, features: VGG19Features, size: int = 128):
        super().__init__()
        self.features, self.size = features, size

    def forward(self, rendered: Tensor, target: Tensor) -> Tensor:  # [H, W, 3] each, RGB in [0, 1] -> []
        fg = target.amax(dim=-1) > 0
        ys, xs = torch.nonzero(fg, as_tuple=True)
        if len(ys) == 0:
            return rendered.sum() * 0.0
        y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1

        def crop(img: Tensor) -> Tensor:
            x = img[y0:y1, x0:x1].permute(2, 0, 1)[None]
            return F.interpolate(x, size=(self.size, self.size), mode="bilinear", align_corners=False)

        fr, ft = self.features(crop(rendered)), self.features(crop(target))
        return sum(id_mrf(fr[k], ft[k].detach()) for k in IDMRF_LAYERS)


def load_network(path: str | Path | torch.nn.Module, what: str) -> torch.nn.Module:
    """A user-supplied network (LPIPS, FID features) on the CPU: a ``torch.export`` program (``.pt2``) or,
    as the published LPIPS / Inception files are, TorchScript (any other suffix); one already loaded is
    returned as it is."""
    import warnings

    if isinstance(path, torch.nn.Module):
        return path
    path = Path(path)
    if not path.is_file():
        raise NotFoundError(f"no {what} model at {path}")
    try:
        if path.suffix == ".pt2":
            return torch.export.load(str(path)).module()
        with warnings.catch_warnings():  # TorchScript is deprecated in torch 2.13 but is what these files are
            warnings.simplefilter("ignore", DeprecationWarning)
            return torch.jit.load(str(path), map_location="cpu").eval()
    except Exception as exc:
        kind = "torch.export" if path.suffix == ".pt2" else "TorchScript"
        raise ArtifactError(f"{path} is not a {kind} {what} model: {exc}") from exc


def lpips_distance(
    model: torch.nn.Module, pred: np.ndarray, gt: np.ndarray,  # model, [H, W, 3] in [0, 1] each
) -> float:
    """LPIPS of one image pair through a user-supplied TorchScript LPIPS network (inputs scaled to [-1, 1])."""
    def t(x: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).permute(2, 0, 1)[None] * 2 - 1

    with torch.no_grad():
        return float(model(t(pred), t(gt)).reshape(-1)[0])


def inception_features(
    model: torch.nn.Module, images: list[np.ndarray], batch: int = 16,  # [H, W, 3] in [0, 1] each
) -> np.ndarray:  # [N, D]
    """Features for FID: images resized to 299², RGB in [0, 255], through the user's TorchScript network."""
    out = []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            x = torch.from_numpy(np.stack(images[i:i + batch]).astype(np.float32)).permute(0, 3, 1, 2) * 255
            x = F.interpolate(x, size=(299, 299), mode="bilinear", align_corners=False)
            out.append(model(x).reshape(len(x), -1).double().numpy())
    return np.concatenate(out)


def frechet_distance(
    mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray,  # [D], [D, D], [D], [D, D]
) -> float:
    """|mu1 - mu2|² + tr(S1 + S2 - 2 (S1 S2)^½), the Fréchet distance of two Gaussians."""
    from scipy import linalg

    covmean, _ = linalg.sqrtm(sigma1 @ sigma2, disp=False)
    if not np.isfinite(covmean).all():  # singular product: regularise (few samples, many dimensions)
        off = np.eye(len(mu1)) * 1e-6
        covmean = linalg.sqrtm((sigma1 + off) @ (sigma2 + off))
    covmean = np.real(covmean)
    d = mu1 - mu2
    return float(d @ d + np.trace(sigma1) + np.trace(sigma2) - 2 * np.trace(covmean))


def fid(real: np.ndarray, fake: np.ndarray) -> float:  # [N, D], [M, D] features
    """FID between two feature sets (Gaussians fitted to each)."""
    return frechet_distance(real.mean(0), np.cov(real, rowvar=False), fake.mean(0), np.cov(fake, rowvar=False))
