"""The splatting renderer (paper §5): differentiable 3D Gaussian rasterisation and 3DGS PLY files."""

from egoavatar.splatting.ply import load_ply, save_ply
from egoavatar.splatting.rasterize import kernel_parallelism, set_kernel_parallelism
from egoavatar.splatting.rendering import rasterization

__all__ = ["kernel_parallelism", "load_ply", "rasterization", "save_ply", "set_kernel_parallelism"]
