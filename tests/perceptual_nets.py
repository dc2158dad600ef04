"""Small stand-ins for the networks users supply (FID features, LPIPS), saved the way those files come."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch


class TinyFeatures(torch.nn.Module):
    """An FID-style feature network: [B, 3, H, W] RGB in [0, 255] -> [B, 8]."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 8, 5, stride=4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x / 255).mean(dim=(2, 3))


class L1Distance(torch.nn.Module):
    """An LPIPS-style distance: (x, y) [B, 3, H, W] -> [B]."""

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return (x - y).abs().mean(dim=(1, 2, 3))


def save_torchscript(module: torch.nn.Module, path: Path) -> Path:
    """Script and save (the published LPIPS / Inception files' format; deprecated in torch 2.13)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(module).save(str(path))
    return path
