"""The splatting renderer (paper §5): differentiable 3D Gaussian rasterisation and 3DGS PLY files."""

from egoavatar.splatting.ply import load_ply, save_ply
from egoavatar.splatting.rendering import rasterization

__all__ = ["load_ply", "rasterization", "save_ply"]
