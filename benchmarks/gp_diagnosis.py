"""GaussianPredictor diagnosis on the hold-out protocol (S1 test_hmd, 12 frames × 5 hold-out views at 256²,
head excluded, ground-truth geometry) — the figures of docs/BENCHMARKS.md, "Session 4 diagnosis".

  free-map   fit free per-texel 59-channel maps (no UNet) by Adam, on a training dataset's dome views
             (--train DIR) or on one test frame's own hold-out views (--train test), and report the
             hold-out PSNR every 100 steps
  checkpoint the hold-out PSNR / SSIM of a GaussianPredictor training checkpoint (torch, no export),
             optionally with its SH colour truncated to a lower degree (--sh-degree)

Run: .venv/bin/python benchmarks/gp_diagnosis.py free-map --train data/s1_train_nohmd_256 --steps 301
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from kornia.losses import ssim_loss

from egoavatar.bundle import AvatarBundle
from egoavatar.evaluation.metrics import masked_psnr_ssim
from egoavatar.evaluation.paper import holdout_selection
from egoavatar.gaussian_predictor import (
    GaussianConfig,
    TexelTable,
    assemble,
    normal_map,
    render_gaussians,
    root_position,
    texel_geometry,
)
from egoavatar.training.gaussian_predictor import ViewDataset, load_net


def holdout_scores(test: ViewDataset, gaussians_of, idx=None) -> tuple[float, float]:
    """Mean PSNR / SSIM over the hold-out views of the test frames ``idx`` (default: the 12 of eval appearance)."""
    cams, all12 = holdout_selection(test, 12)
    idx = all12 if idx is None else idx
    ps, ss = [], []
    with torch.no_grad():
        for f in idx:
            g = gaussians_of(int(f))
            for c in cams:
                rgb, body, head = test.image(c, int(f))
                p, s = masked_psnr_ssim(render_gaussians(g, c)[0].numpy(), rgb.numpy(), body.numpy(), head.numpy())
                ps.append(p)
                ss.append(s)
    return float(np.nanmean(ps)), float(np.nanmean(ss))


def free_map(args, char, test: ViewDataset) -> None:
    cfg = GaussianConfig(uv_resolution=args.uv)
    table = TexelTable.build(char, cfg.uv_resolution)
    raw = torch.zeros(1, 59, cfg.uv_resolution, cfg.uv_resolution, requires_grad=True)
    opt = torch.optim.Adam([raw], lr=2e-2)

    def gaussians(vertices: np.ndarray, r: torch.Tensor) -> dict:
        pos, _, q = texel_geometry(torch.from_numpy(vertices[None]), char.template.faces, table)
        return {k: x[0] for k, x in assemble(r, table, pos, q, cfg).items()}

    if args.train == "test":  # one test frame, fitted to its own hold-out views (capacity)
        cams, idx = holdout_selection(test, 12)
        data, frames, views = test, [int(idx[3])], cams
        scored = [int(idx[3])]
    else:
        data = ViewDataset(Path(args.train))
        frames, views = list(range(len(data))), data.cameras
        scored = [int(f) for f in holdout_selection(test, 12)[1][::3]]  # 4 of the 12 frames
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    for step in range(args.steps):
        f = frames[int(rng.integers(len(frames)))]
        g = gaussians(data.vertices[f], raw)
        chosen = views if args.train == "test" else [views[int(i)] for i in rng.choice(len(views), 3, replace=False)]
        loss = 0.0
        for cam in chosen:
            target = data.image(cam, f)[0]
            rgb = render_gaussians(g, cam)[0]
            loss = loss + (rgb - target).abs().mean() + 0.2 * ssim_loss(
                rgb.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], 7)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == args.steps - 1:
            psnr, _ = holdout_scores(test, lambda ff: gaussians(test.vertices[ff], raw.detach()), scored)
            print(f"step {step}: loss {float(loss.detach()):.4f}, hold-out PSNR {psnr:.2f} dB "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)


def checkpoint(args, char, test: ViewDataset) -> None:
    net = load_net(Path(args.checkpoint))
    table = TexelTable.build(char, net.cfg.uv_resolution)

    def gaussians(f: int) -> dict:
        pos, n, q = texel_geometry(torch.from_numpy(test.vertices[f][None]), char.template.faces, table)
        with torch.no_grad():
            raw = net(normal_map(n, table), torch.from_numpy(root_position(test.theta[f], char)[None]))
        g = {k: x[0] for k, x in assemble(raw, table, pos, q, net.cfg).items()}
        if args.sh_degree is not None:  # view dependence truncated: higher SH bands zeroed
            g["sh"] = g["sh"].clone()
            g["sh"][:, (args.sh_degree + 1) ** 2:] = 0
        return g

    psnr, ssim = holdout_scores(test, gaussians)
    print({"psnr_gt_geometry": psnr, "ssim_gt_geometry": ssim, "sh_degree": args.sh_degree})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--test", default="data/s1_test_hmd")
    p.add_argument("--seed", type=int, default=0)
    sub = p.add_subparsers(dest="cmd", required=True)
    fm = sub.add_parser("free-map")
    fm.add_argument("--train", required=True, help="a training dataset directory, or 'test'")
    fm.add_argument("--steps", type=int, default=301)
    fm.add_argument("--uv", type=int, default=128)
    ck = sub.add_parser("checkpoint")
    ck.add_argument("checkpoint")
    ck.add_argument("--sh-degree", type=int, default=None, help="truncate the SH colour to this degree")
    args = p.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1 if args.cmd == "free-map" else 2)
    char = AvatarBundle.open("s1").character()
    test = ViewDataset(Path(args.test))
    (free_map if args.cmd == "free-map" else checkpoint)(args, char, test)


if __name__ == "__main__":
    main()
