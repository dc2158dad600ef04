"""`egoavatar gaussians ...`: train, export and evaluate the GaussianPredictor."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import torch
import typer

from egoavatar.bundle import AvatarBundle, register_component
from egoavatar.cli.common import console, handle_errors
from egoavatar.errors import InvalidInputError
from egoavatar.gaussian_predictor import (
    INT8_COMPONENT,
    GaussianConfig,
    GaussianPredictor,
    export_onnx,
    quantize_onnx,
    render_gaussians,
    root_position,
)
from egoavatar.training.gaussian_predictor import TrainConfig, ViewDataset, checkpoint_config, load_net
from egoavatar.training.gaussian_predictor import train as run
from egoavatar.video import write_video
from egoavatar.views import named_view

app = typer.Typer(help="The GaussianPredictor (appearance): training, export, evaluation.", no_args_is_help=True)


@app.command()
@handle_errors
def train(
    dataset: Annotated[Path, typer.Option(help="Studio dataset with dome views (train_nohmd).")],
    out: Annotated[Path, typer.Option(help="Run directory (checkpoint, loss.png, train.json); resumes if present.")],
    avatar: Annotated[str, typer.Option()] = "s1",
    minutes: Annotated[float, typer.Option(help="Wall-clock budget.")] = 20.0,
    uv: Annotated[int, typer.Option(help="UV resolution (realtime 128, quality 512).")] = 128,
    width: Annotated[float, typer.Option(help="UNet channel multiplier (1.0 = the paper's).")] = 0.25,
    views_per_step: Annotated[int, typer.Option()] = 3,
    seed: Annotated[int, typer.Option()] = 0,
    texture_only: Annotated[bool, typer.Option("--texture-only", help="Train the DDC-style baseline (a "
                                               "view-independent dynamic texture) instead.")] = False,
    idmrf_weights: Annotated[Path | None, typer.Option(help="A torchvision VGG19 state dict: turns the ID-MRF "
                                                       "loss on (off without: no weights offline).")] = None,
) -> None:
    """Train on multi-view images with L1 + SSIM, + ID-MRF when VGG19 weights are given."""
    _run_training("training", avatar, dataset, out,
                  GaussianConfig(uv_resolution=uv, width=width, texture_only=texture_only),
                  TrainConfig(minutes=minutes, views_per_step=views_per_step, seed=seed,
                              idmrf_weights=str(idmrf_weights) if idmrf_weights else None))


def _run_training(label: str, avatar: str, dataset: Path, out: Path, gcfg, tcfg) -> None:
    """The training loop under a progress bar (step, loss), then its metadata printed."""
    from rich.progress import Progress


    with Progress(console=console) as bar:
        task = bar.add_task(label, total=None)
        meta = run(avatar, dataset, out, gcfg, tcfg,
                   progress=lambda s, loss: bar.update(task, description=f"{label}: step {s} loss {loss:.4f}"))
    console.print(json.dumps(meta, indent=1))


@app.command()
@handle_errors
def finetune(
    init: Annotated[Path, typer.Option(help="The train_nohmd checkpoint.pt (its head is kept).")],
    dataset: Annotated[Path, typer.Option(help="Studio dataset with dome views of the train_hmd sequence.")],
    out: Annotated[Path, typer.Option(help="Run directory (checkpoint, loss.png, train.json); resumes if present.")],
    avatar: Annotated[str, typer.Option()] = "s1",
    minutes: Annotated[float, typer.Option(help="Wall-clock budget.")] = 12.0,
    lr: Annotated[float, typer.Option(help="UNet learning rate (the per-texel base map's rate keeps the train command's ratio).")] = 3e-4,
    views_per_step: Annotated[int, typer.Option()] = 3,
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Fine-tune the body Gaussians on train_hmd (paper "Training Scheme"): head and headset pixels out of
    the loss, the head texels held to the train_nohmd model's outputs."""
    _run_training("fine-tuning", avatar, dataset, out, checkpoint_config(init),
                  TrainConfig(minutes=minutes, views_per_step=views_per_step, seed=seed, init=str(init),
                              body_only=True, lr=lr, lr_base=lr * TrainConfig.lr_base / TrainConfig.lr))


@app.command()
@handle_errors
def export(
    checkpoint: Annotated[Path, typer.Option(help="A training checkpoint.pt.")],
    avatar: Annotated[str, typer.Option()] = "s1",
) -> None:
    """Export to ONNX into the avatar bundle, parity-checked against torch (component gaussian_predictor, or
    texture_predictor for a --texture-only baseline)."""
    import onnxruntime as ort

    bundle = AvatarBundle.open(avatar)
    net = load_net(checkpoint)
    component = "texture_predictor" if net.cfg.texture_only else "gaussian_predictor"
    path = export_onnx(net, bundle.root / f"{component}.onnx")
    R = net.cfg.uv_resolution
    x, r = torch.randn(1, 3, R, R), torch.randn(1, 3)
    with torch.no_grad():
        ref = net(x, r).numpy()
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"normals": x.numpy(), "root": r.numpy()})[0]
    err = float(np.abs(got - ref).max())
    if err > 1e-4:
        raise RuntimeError(f"ONNX parity {err:.2e} > 1e-4")
    cmd = f"egoavatar gaussians export --checkpoint {checkpoint} --avatar {avatar}"
    register_component(bundle.root, component, f"{component}.onnx", cmd, bundle.subject)
    console.print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB, ONNX parity {err:.1e})")


@app.command()
@handle_errors
def quantize(
    calibration: Annotated[Path, typer.Option(help="A training capture (train_hmd): its ground-truth meshes calibrate "
                                              "the int8 ranges.")],
    val: Annotated[Path, typer.Option(help="A validation capture with hold-out views (prior_val, --views holdout): "
                                      "the int8 model is kept only if its hold-out PSNR is within --max-loss-db.")],
    avatar: Annotated[str, typer.Option()] = "s1",
    frames: Annotated[int, typer.Option(help="Validation frames (evenly spread), each in every hold-out view.")] = 12,
    max_loss_db: Annotated[float, typer.Option(help="Largest hold-out PSNR loss against the float model.")] = 0.05,
) -> None:
    """Quantise the bundle's GaussianPredictor to int8 for the realtime preset (component gaussian_predictor_int8):
    convolutions in int8 but the output layer, calibrated on --calibration, adopted on --val's hold-out PSNR."""
    import tempfile

    from egoavatar.dataset import StudioDataset
    from egoavatar.evaluation.paper import appearance

    bundle = AvatarBundle.open(avatar)
    float_path = bundle.path("gaussian_predictor")
    gp = GaussianPredictor(bundle.character(), float_path)
    if gp.cfg.texture_only:
        raise InvalidInputError("the bundle's gaussian_predictor is a texture-only baseline")
    cal = StudioDataset(calibration)
    verts, theta = cal.meshes()["template_vertices"], cal.motion()["theta"]
    feeds = (gp.inputs(verts[f], root_position(theta[f], gp.char))[0] for f in range(len(verts)))
    data = ViewDataset(val)
    rows = {"gt": (data.theta, data.vertices)}
    with tempfile.TemporaryDirectory() as tmp:
        cand = quantize_onnx(float_path, Path(tmp) / f"{INT8_COMPONENT}.onnx", feeds)
        scores = {name: appearance(avatar, val, rows, frames, component=comp, data=data)["gt"]
                  for name, comp in (("float", "gaussian_predictor"), ("int8", cand))}
        loss = scores["float"]["psnr"] - scores["int8"]["psnr"]
        console.print(f"hold-out PSNR on {val} ({frames} frames): float {scores['float']['psnr']:.3f} dB, "
                      f"int8 {scores['int8']['psnr']:.3f} dB (SSIM {scores['float']['ssim']:.4f} / "
                      f"{scores['int8']['ssim']:.4f})")
        if loss > max_loss_db:
            raise InvalidInputError(f"int8 loses {loss:.3f} dB against the float model (over {max_loss_db:g}); "
                                    "not registered")
        dst = bundle.root / f"{INT8_COMPONENT}.onnx"
        dst.write_bytes(cand.read_bytes())
    cmd = (f"egoavatar gaussians quantize --calibration {calibration} --val {val} --avatar {avatar} --frames {frames} "
           f"--max-loss-db {max_loss_db:g}")
    register_component(bundle.root, INT8_COMPONENT, dst.name, cmd, bundle.subject, {
        "source_sha256": bundle.manifest["components"]["gaussian_predictor"]["sha256"],
        "val": {"dataset": str(val), "frames": frames, "psnr_float": round(scores["float"]["psnr"], 4),
                "psnr_int8": round(scores["int8"]["psnr"], 4), "ssim_float": round(scores["float"]["ssim"], 5),
                "ssim_int8": round(scores["int8"]["ssim"], 5)}})
    console.print(f"wrote {dst} ({dst.stat().st_size / 1e6:.2f} MB), registered as {INT8_COMPONENT}")


def save_contact_sheet(path: Path, images: list[np.ndarray], cols: int = 6) -> None:
    h, w = images[0].shape[:2]
    rows = (len(images) + cols - 1) // cols
    sheet = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i, im in enumerate(images):
        sheet[(i // cols) * h:(i // cols + 1) * h, (i % cols) * w:(i % cols + 1) * w] = im
    cv2.imwrite(str(path), sheet[:, :, ::-1])


@app.command()
@handle_errors
def media(
    dataset: Annotated[Path, typer.Option(help="Studio test_hmd dataset with hold-out views.")] = Path("data/s1_test_hmd"),
    avatar: Annotated[str, typer.Option()] = "s1",
    out: Annotated[Path, typer.Option(help="Directory for the MP4 and the PNG.")] = Path("docs/media"),
    frames: Annotated[int, typer.Option(help="Frames of the orbit video (from the start of the sequence).")] = 90,
    stride: Annotated[int, typer.Option(help="Use every N-th frame of the sequence.")] = 3,
    size: Annotated[int, typer.Option(help="Orbit view size (px).")] = 256,
) -> None:
    """An orbit of the avatar over the test sequence (ground-truth geometry) as MP4, and a contact sheet
    of the hold-out views (ground truth above, ours below) as PNG."""
    from rich.progress import track

    bundle = AvatarBundle.open(avatar)
    gp = GaussianPredictor.from_bundle(bundle)
    data = ViewDataset(dataset)
    out.mkdir(parents=True, exist_ok=True)
    idx = list(range(0, min(len(data), frames * stride), stride))
    video = []
    for k, f in enumerate(track(idx, description="orbit", console=console)):
        g = gp.predict(data.vertices[f], root_position(data.theta[f], gp.char))
        root = root_position(data.theta[f], gp.char)
        rgb, _ = render_gaussians(g, named_view("orbit", root, 4 * k, size=size))
        video.append((rgb.numpy() * 255).astype(np.uint8))
    mp4 = out / f"gaussian_predictor_{bundle.subject}_orbit.mp4"
    write_video(mp4, video, 25.0 / stride)
    cams = [c for c in data.cameras if c.name.startswith("holdout")] or data.cameras
    tiles = []
    for f in np.linspace(0, len(data) - 1, 3).round().astype(int):
        g = gp.predict(data.vertices[f], root_position(data.theta[f], gp.char))
        gt = [(data.image(c, int(f))[0].numpy() * 255).astype(np.uint8) for c in cams]
        ours = [(render_gaussians(g, c)[0].numpy() * 255).astype(np.uint8) for c in cams]
        tiles += gt + ours
    png = out / f"gaussian_predictor_{bundle.subject}_holdout.png"
    save_contact_sheet(png, tiles, cols=len(cams))
    console.print(f"wrote {mp4} ({len(video)} frames) and {png} (rows: ground truth, ours; 3 frames × {len(cams)} "
                  f"hold-out views)")
