"""Character model figures: counts, fidelity, and the speed of M(θ) on this machine.

Run: make bench  (or .venv/bin/python benchmarks/bench_character.py)"""

from __future__ import annotations

import json
import sys
import time

import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.character import skeleton as S


def timeit(fn, repeat: int = 20) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t) / repeat


def main() -> None:
    torch.manual_seed(0)
    rows = {}
    for subject in ("s1", "s2", "s3"):
        char = AvatarBundle.open(subject).character()
        info = char.info()
        row = {k: info[k] for k in ("vertices", "faces", "graph_nodes", "max_skin_weight_row_error",
                                    "uv_coverage_256", "surface_error_cm", "hausdorff_cm", "height_m")}
        if subject == "s1":
            with torch.no_grad():
                for B in (1, 64):
                    th = torch.zeros(B, S.NUM_DOF)
                    row[f"pose_ms_B{B}"] = 1e3 * timeit(lambda th=th, c=char: c.pose(th))
                    R = torch.eye(3).expand(B, char.num_nodes, 3, 3).contiguous()
                    t = torch.zeros(B, char.num_nodes, 3)
                    row[f"pose_with_graph_ms_B{B}"] = 1e3 * timeit(lambda th=th, R=R, t=t, c=char: c.pose(th, R, t))
        rows[subject] = row
    json.dump({"torch_threads": torch.get_num_threads(), "character": rows}, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
