"""`egoavatar studio ...`: the virtual capture studio."""

from __future__ import annotations

import json
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from egoavatar.cli.common import console, handle_errors
from egoavatar.errors import InvalidInputError
from egoavatar.paths import assets_dir
from egoavatar.studio.appearance import make_skin_detail
from egoavatar.studio.capture import FPS, CaptureConfig
from egoavatar.studio.capture import capture as run_capture
from egoavatar.studio.generic import capture_generic
from egoavatar.studio.mocap import import_clips
from egoavatar.studio.parts import capture_parts, merge_full_rate
from egoavatar.studio.protocol import protocol_report

app = typer.Typer(help="The virtual capture studio: motion, clothing, cameras, ray-cast datasets.", no_args_is_help=True)


def _bar() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console)


@app.command()
@handle_errors
def capture(
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset directory to write.")],
    subject: Annotated[str, typer.Option(help="s1, s2 or s3.")] = "s1",
    sequence: Annotated[str, typer.Option(help="train_nohmd, train_hmd, test_hmd or generic.")] = "test_hmd",
    motion: Annotated[list[str] | None, typer.Option(help="Clip name (e.g. 02_01), BVH path, or a calibration pose (tpose, apose); repeatable. Default: the sequence's clips.")] = None,
    frames: Annotated[int | None, typer.Option(help="Only the first N frames at 25 fps.")] = None,
    stride: Annotated[int, typer.Option(help="Record every k-th frame (motion and cloth still simulated at 25 fps).")] = 1,
    views: Annotated[str, typer.Option(help="Studio views besides ego: 0, N (training views), holdout, train, all, or names.")] = "holdout",
    size: Annotated[int, typer.Option(help="Studio view resolution (square, up to 4096).")] = 512,
    ego_scale: Annotated[float, typer.Option(help="Ego image scale of the native 1280×1024.")] = 0.25,
    outdoor: Annotated[bool, typer.Option(help="Outdoor lighting and background (robustness test).")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the stochastic cloth movement.")] = 0,
    workers: Annotated[int, typer.Option(help="Rendering processes.")] = 2,
    force: Annotated[bool, typer.Option(help="Overwrite an existing dataset directory.")] = False,
    protocol: Annotated[int, typer.Option(help="Data protocol (docs/STUDIO.md): 1 (the frozen original split) or 2 "
                                               "(the whole library; captured in parts).")] = 1,
    shard: Annotated[str | None, typer.Option(help="k/n: capture only parts i with i % n == k (run n side by side "
                                                   "with --workers 1; implies a parted capture).")] = None,
    phases: Annotated[int, typer.Option(help="Parted capture: record each chunk as this many interleaved parts "
                                             "(every k-th frame), the first of every chunk first.")] = 1,
    chunk: Annotated[int, typer.Option(help="Parted capture: 25 fps frames per part (before --phases).")] = 500,
    phase: Annotated[int | None, typer.Option(help="Parted capture: only this phase's parts (0 .. --phases - 1), "
                                                   "e.g. to add a later phase first.")] = None,
    chunks: Annotated[str | None, typer.Option(help="Parted capture: a:b, only chunks a ≤ i < b (in the sequence's "
                                                    "round-robin order), e.g. those a stopped capture did not reach.")] = None,
) -> None:
    """Render a studio dataset (ego fisheye video + dome views + ground truth). Protocol 2, --shard or --phases
    write a parted capture (resumable: rerun the same command to continue; docs/STUDIO.md)."""

    parted = protocol != 1 or shard is not None or phases > 1 or phase is not None or chunks is not None
    if out.exists() and any(out.iterdir()):
        if force:
            shutil.rmtree(out)
        elif not parted:
            raise InvalidInputError(f"{out} exists and is not empty; pass --force to overwrite")
    command = "egoavatar studio capture " + " ".join(shlex.quote(a) for a in sys.argv[3:]) if len(sys.argv) > 3 else ""
    cfg = CaptureConfig(subject=subject, sequence=sequence, motion=list(motion or []), frames=frames, views=views,
                        size=size, ego_scale=ego_scale, outdoor=outdoor, seed=seed, workers=max(1, workers),
                        stride=stride, command=command)

    if parted:
        try:
            k, n = (int(x) for x in (shard or "0/1").split("/"))
        except ValueError:
            raise InvalidInputError(f"--shard must be k/n (e.g. 0/2), got {shard!r}") from None
        try:
            chunk_range = None if chunks is None else tuple(int(x) for x in chunks.split(":"))
            if chunk_range is not None and len(chunk_range) != 2:
                raise ValueError
        except ValueError:
            raise InvalidInputError(f"--chunks must be a:b (e.g. 34:85), got {chunks!r}") from None
        with _bar() as bar:
            task = bar.add_task(f"capturing {subject}/{sequence} (protocol {protocol}, shard {k}/{n})", total=None,
                                rate="")
            t0 = [time.perf_counter()]

            def part_progress(done: int, total: int) -> None:
                rate = done / max(time.perf_counter() - t0[0], 1e-9)
                bar.update(task, completed=done, total=total, rate=f"{rate:.1f} frames/s")

            index = capture_parts(cfg, out, protocol=protocol, chunk=chunk, phases=phases, shard=(k, n),
                                  progress=part_progress, phase=phase, chunks=chunk_range)
        mine = index["this_shard"]
        console.print(f"shard {k}/{n}: recorded {mine['recorded_frames']} frames in {mine['seconds']:.0f} s "
                      f"({mine['recorded_frames'] / max(mine['seconds'], 1e-9):.2f} frames/s); {out} holds "
                      f"{index['finished_parts']} of {len(index['parts'])} parts"
                      + (" — complete (parts.json written)" if index["finished_parts"] >= len(index["parts"]) else ""))
        return

    with _bar() as bar:
        task = bar.add_task(f"rendering {subject}/{sequence}", total=None, rate="")
        t0 = [time.perf_counter()]

        def progress(done: int, total: int) -> None:
            rate = done / max(time.perf_counter() - t0[0], 1e-9)
            bar.update(task, completed=done, total=total, rate=f"{rate:.1f} frames/s")

        meta = run_capture(cfg, out, progress)
    console.print(f"wrote {meta['frames']} frames × {len(meta['views']) + 1} cameras to {out} "
                  f"in {meta['seconds']['total']:.1f} s (cloth − LBS on loose regions: mean "
                  f"{meta['cloth_minus_lbs_cm']['loose_mean']:.2f} cm, max {meta['cloth_minus_lbs_cm']['loose_max']:.2f} cm)")


@app.command()
@handle_errors
def generic(
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory of per-person datasets.")],
    people: Annotated[int, typer.Option(help="Random people (anny phenotypes).")] = 16,
    frames: Annotated[int, typer.Option(help="Frames per person.")] = 300,
    seed: Annotated[int, typer.Option()] = 0,
    ego_scale: Annotated[float, typer.Option(help="Ego image scale of the native 1280×1024.")] = 0.25,
    workers: Annotated[int, typer.Option(help="Rendering processes.")] = 2,
    pose_variety: Annotated[float, typer.Option(min=0.0, max=0.5, help=(
        "New motions from the pool's clips: arms swapped in from other clips and smooth joint-angle offsets of "
        "this fraction of each DoF's range (0 = the clips as captured)."))] = 0.0,
    shard: Annotated[str, typer.Option(help="k/n: capture only people i with i % n == k (run n side by side, "
                                            "--workers 1 each).")] = "0/1",
    leg_swap: Annotated[float, typer.Option(min=0.0, max=1.0, help=(
        "Chance that both legs come from another pool clip, the root then shifted so the feet stay on the floor "
        "(0 = the legs stay with the clip, as in earlier sets)."))] = 0.0,
    clip_seconds: Annotated[float, typer.Option(min=0.0, help=(
        "Cut each person's motion to one random window of this many seconds (cheaper people: the cloth is "
        "simulated through every frame of the motion; 0 = the whole motion)."))] = 0.0,
    protocol: Annotated[int, typer.Option(help="Data protocol of the clip pool: 1 (24 clips) or 2 (the library "
                                               "but protocol 2's test and the motion prior's clips).")] = 1,
) -> None:
    """Ego-only datasets of random people for detector pretraining (resumable; needs the 'studio' extra)."""

    try:
        k, n = (int(x) for x in shard.split("/"))
    except ValueError:
        raise InvalidInputError(f"--shard must be k/n (e.g. 0/2), got {shard!r}") from None
    command = "egoavatar studio generic " + " ".join(shlex.quote(a) for a in sys.argv[3:])
    with _bar() as bar:
        task = bar.add_task("random people", total=people, rate="")
        capture_generic(out, people, frames, seed, ego_scale, workers,
                        lambda d, t: bar.update(task, completed=d, total=t), command, pose_variety, (k, n), leg_swap,
                        clip_seconds, protocol)
    console.print(f"wrote {people} people to {out}")


@app.command()
@handle_errors
def protocol(
    number: Annotated[int, typer.Option("--protocol", help="Data protocol: 1 or 2.")] = 2,
    subject: Annotated[str, typer.Option(help="Whose keypoints (s1, s2, s3).")] = "s1",
    every: Annotated[int, typer.Option(help="Use every n-th 25 fps pose of the test and training motions.")] = 2,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """Per test clip, the PA-MPJPE of its poses to the nearest training pose (how unseen the test motions are)."""

    rep = protocol_report(number, subject, max(1, every))
    for clip, r in rep["clips"].items():
        console.print(f"{clip}: {r['poses']} poses, nearest training pose {r['min_cm']:.2f}–{r['max_cm']:.2f} cm "
                      f"(median {r['median_cm']:.2f})")
    console.print(f"protocol {number}, {subject}: {rep['test_poses']} test poses against {rep['training_poses']} "
                  f"training poses of {rep['training_clips']} clips: {rep['min_cm']:.2f}–{rep['max_cm']:.2f} cm "
                  f"(median {rep['median_cm']:.2f}; paper 1.56–14.0 cm)")
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(rep, indent=1) + "\n")


@app.command("merge-parts")
@handle_errors
def merge_parts(
    src: Annotated[Path, typer.Argument(help="A parted capture (protocol 2, --phases): its chunks with every phase.")],
    out: Annotated[Path, typer.Option("--out", help="The merged 25 fps studio dataset (a new directory).")],
) -> None:
    """Merge a parted capture's 25 fps sequences into one ordinary studio dataset, chunk after chunk (for the
    whole-sequence evaluations: eval paper, eval appearance)."""
    with _bar() as bar:
        task = bar.add_task(f"merging {src}", total=None, rate="")
        meta = merge_full_rate(src, out, progress=lambda d, t: bar.update(task, completed=d, total=t))
    console.print(f"{out}: {meta['frames']} frames at 25 fps from {meta['merged_from']['chunks']} chunks "
                  f"({meta['merged_from']['parts']} parts)")


@app.command("import-mocap")
@handle_errors
def import_mocap(
    sources: Annotated[list[Path], typer.Argument(help="BVH files or folders (e.g. ../shared/mocap/cmu_mb).")],
    out: Annotated[Path, typer.Option(help="Where the compact clips go.")] = assets_dir() / "mocap",
) -> None:
    """Copy BVH clips into the project as compact .npz files (with the CMU acknowledgment)."""

    written = import_clips([str(s) for s in sources], out)
    console.print(f"wrote {len(written)} clips to {out}")


@app.command()
@handle_errors
def textures() -> None:
    """Rebuild assets/studio/skin_detail.png from anny's MakeHuman skin maps (needs the 'studio' extra)."""

    console.print(f"wrote {make_skin_detail()}")


@app.command()
@handle_errors
def sample(
    out: Annotated[Path, typer.Option(help="Where the sample goes.")] = assets_dir() / "samples" / "s1_test_hmd",
    seconds: Annotated[float, typer.Option(help="Length of the clip.")] = 12.0,
) -> None:
    """The committed demo sample: S1's test_hmd egocentric video (+ head_pose.csv), ego camera only."""


    frames = round(seconds * FPS)
    cfg = CaptureConfig(subject="s1", sequence="test_hmd", frames=frames, views="0", command="egoavatar studio sample")
    with tempfile.TemporaryDirectory() as tmp, _bar() as bar:
        task = bar.add_task("rendering the sample", total=frames, rate="")
        meta = run_capture(cfg, Path(tmp) / "ds", lambda d, t: bar.update(task, completed=d, total=t))
        out.mkdir(parents=True, exist_ok=True)
        for name in ("ego.mp4", "head_pose.csv", "cameras.json"):
            shutil.copy(Path(tmp) / "ds" / name, out / name)
        (out / "sample.json").write_text(json.dumps({k: meta[k] for k in ("subject", "sequence", "frames", "fps", "clips")}, indent=1))
    console.print(f"wrote {out}")
