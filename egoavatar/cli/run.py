"""`egoavatar run`: the whole pipeline in one process on a video file."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from egoavatar.bundle import AvatarBundle
from egoavatar.bvh import write_bvh
from egoavatar.character.export import mesh_trimesh
from egoavatar.cli.common import console, handle_errors
from egoavatar.cli.gaussians import save_contact_sheet
from egoavatar.errors import InvalidInputError
from egoavatar.pipeline.embedded import run_video
from egoavatar.video import read_video, write_video


def _decode(view) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(view.image, np.uint8), cv2.IMREAD_COLOR)
    return img[:, :, ::-1]


def _fit(img: np.ndarray, h: int) -> np.ndarray:
    return cv2.resize(img, (round(img.shape[1] * h / img.shape[0]), h), interpolation=cv2.INTER_AREA)


@handle_errors
def run(
    video: Annotated[Path, typer.Argument(help="Egocentric fisheye video (mp4/mov/mkv).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output MP4.")],
    head_pose: Annotated[Path | None, typer.Option(help="head_pose.csv (frame,tx,ty,tz,qw,qx,qy,qz); default: static.")] = None,
    avatar: Annotated[str, typer.Option(help="Avatar bundle name or directory.")] = "s1",
    views: Annotated[str, typer.Option(help="Comma-separated named views: front, orbit, side, back, ego.")] = "front,orbit",
    preset: Annotated[str, typer.Option(help="realtime | quality")] = "realtime",
    side_by_side: Annotated[bool, typer.Option(help="Put the egocentric input left of the renders.")] = True,
    bvh: Annotated[Path | None, typer.Option(help="Also write the solved motion as BVH.")] = None,
    meshes: Annotated[Path | None, typer.Option(help="Also write one GLB per frame into this directory.")] = None,
    gaussians: Annotated[Path | None, typer.Option(help="Also write one 3DGS PLY per frame into this directory.")] = None,
    contact_sheet: Annotated[Path | None, typer.Option(help="Also write a PNG contact sheet.")] = None,
) -> None:
    """Run detector → IK → deformers → Gaussians on a video and write the rendered MP4."""
    names = [v.strip() for v in views.split(",") if v.strip()]
    if not names:
        raise InvalidInputError("--views needs at least one view")
    if preset not in ("realtime", "quality"):
        raise InvalidInputError("--preset must be realtime or quality")
    for target in (out, bvh, contact_sheet):  # create output folders up front: fail before the work, not after
        if target is not None:
            target.parent.mkdir(parents=True, exist_ok=True)
    char = AvatarBundle.open(avatar).character()
    decoded = list(read_video(video))  # once: the pipeline's input and the side-by-side column
    if not decoded:
        raise InvalidInputError(f"{video} has no frames")
    clip, fps = [f for f, _ in decoded], decoded[0][1]
    inputs = clip if side_by_side else None
    t0 = time.perf_counter()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
                  TimeElapsedColumn(), console=console) as bar:
        task = bar.add_task("avatar", total=len(clip), rate="")
        results, times = run_video(clip, avatar, char, names, preset, head_pose,
                                   outputs=("gaussians",) if gaussians else (),
                                   on_frame=lambda s, r: bar.update(task, completed=s + 1,
                                                                    rate=f"{(s + 1) / (time.perf_counter() - t0):.2f} frames/s"))
    elapsed = time.perf_counter() - t0
    frames, thetas, errors = [], [], 0
    for i, res in enumerate(results):
        if res.WhichOneof("result") != "frame":
            errors += 1
            console.print(f"[yellow]frame {i}: {res.error.stage}: {res.error.message}[/yellow]")
            continue
        imgs = [_decode(v) for v in res.frame.views]
        h = imgs[0].shape[0]
        row = ([_fit(inputs[i], h)] if inputs is not None else []) + [_fit(im, h) for im in imgs]
        frames.append(np.concatenate(row, axis=1))
        thetas.append(np.asarray(res.frame.theta, np.float32))
        if meshes is not None:
            meshes.mkdir(parents=True, exist_ok=True)
            v = np.frombuffer(res.frame.vertices, dtype="<f4").reshape(-1, 3)
            mesh_trimesh(v, char.template).export(meshes / f"{i:06d}.glb")
        if gaussians is not None and res.frame.gaussians_ply:
            gaussians.mkdir(parents=True, exist_ok=True)
            (gaussians / f"{i:06d}.ply").write_bytes(res.frame.gaussians_ply)
    if not frames:
        raise InvalidInputError("no frame could be processed")
    write_video(out, frames, fps)
    if bvh is not None:
        write_bvh(bvh, char, np.stack(thetas), fps)
    if contact_sheet is not None:
        pick = np.linspace(0, len(frames) - 1, min(12, len(frames))).round().astype(int)
        save_contact_sheet(contact_sheet, [frames[i] for i in pick], cols=3)
    stats = {"frames": len(results), "errors": errors, "seconds": elapsed, "frames_per_s": len(results) / elapsed,
             "ms_per_stage": times.summary()}
    console.print(json.dumps(stats, indent=1))
    console.print(f"wrote {out}")

