"""Constants shared by the torch definition (``projection``) and the numba kernels (``_cpu_project``)."""

from __future__ import annotations

MAX_EXTEND = 3.33  # gsplat's bound on the radius in standard deviations

# Real spherical-harmonics constants of 3DGS / gsplat (``sh_coeffs_to_color_fast``).
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435)
