"""`egoavatar eval ...`: every component's evaluation on a studio dataset (JSON out)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from egoavatar.cli.common import FlipTestOpt, console, handle_errors
from egoavatar.cli.geometry import eval_geometry
from egoavatar.evaluation.ik import eval_ik
from egoavatar.evaluation.paper import appearance_report, markdown, orderings, paper_tables, robustness
from egoavatar.evaluation.pose import eval_pose

app = typer.Typer(help="Evaluate components on studio datasets (paper metrics).", no_args_is_help=True)

AvatarOpt = Annotated[str, typer.Option(help="Avatar bundle name or directory.")]
DatasetOpt = Annotated[Path, typer.Option(help="A studio test_hmd dataset directory.")]
JsonOpt = Annotated[Path | None, typer.Option("--json", help="Write the figures here.")]


def _emit(res: dict, json_out: Path | None) -> None:
    text = json.dumps(res, indent=1)
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(text + "\n")
    console.print(text)


@app.command()
@handle_errors
def pose(dataset: DatasetOpt, avatar: AvatarOpt = "assets/avatars/s1", json_out: JsonOpt = None,
         generic: Annotated[Path | None, typer.Option(help="Generic ONNX to compare with (default "
                                                          "assets/models/pose_detector_generic.onnx).")] = None,
         flip_test: FlipTestOpt = None,
         threads: Annotated[int, typer.Option(help="onnxruntime threads.")] = 1,
         every: Annotated[int, typer.Option(help="Evaluate every n-th frame.")] = 1,
         ) -> None:
    """EgoPoseDetector: MPJPE generic vs personalised (per joint group and clip), PA-MPJPE, silhouette IoU,
    ONNX ms/frame."""
    _emit(eval_pose(avatar, dataset, json_out, generic, threads, every, flip_test), None)


@app.command()
@handle_errors
def ik(dataset: DatasetOpt, avatar: AvatarOpt = "assets/avatars/s1", json_out: JsonOpt = None,
       joints: Annotated[str, typer.Option(help="detector (run the bundle's detector), gt-noisy, or an .npz")] = "detector") -> None:
    """IKSolver: MPJPE with/without E_Reg, on noisy GT joints and on the detector's joints; jitter; ms/frame."""
    _emit(eval_ik(avatar, dataset, joints), json_out)


@app.command()
@handle_errors
def geometry(dataset: DatasetOpt, avatar: AvatarOpt = "assets/avatars/s1", json_out: JsonOpt = None,
             theta: Annotated[str, typer.Option(help="detector (detector + IK: the pipeline's), gt, ik-gt-noisy, "
                                                    "or a .npy of θ [T,54]")] = "detector",
             mask: Annotated[str, typer.Option(help="EgoDeformer target: detector or gt silhouettes")] = "detector",
             preset: Annotated[str, typer.Option(help="realtime, quality or both")] = "both",
             every: Annotated[int, typer.Option(help="Evaluate every N-th frame")] = 4,
             quality_frames: Annotated[int, typer.Option(help="Frames the 1000-iteration preset runs on")] = 4) -> None:
    """MotionDeformer / EgoDeformer: P2SD (cm, head excluded) and egocentric silhouette IoU."""
    _emit(eval_geometry(avatar, dataset, json_out, preset=preset, theta=theta, every=every,
                        quality_frames=quality_frames, log=lambda m: console.print(m, highlight=False), mask=mask), None)


@app.command()
@handle_errors
def appearance(dataset: DatasetOpt, avatar: AvatarOpt = "assets/avatars/s1", json_out: JsonOpt = None,
               frames: Annotated[int, typer.Option(help="Frames evaluated (evenly spread).")] = 40,
               every: Annotated[int, typer.Option(help="P2SD (reported beside) on every N-th frame")] = 8,
               lpips_model: Annotated[Path | None, typer.Option(
                   envvar="EGOAVATAR_LPIPS_MODEL", help="An LPIPS network (TorchScript or torch.export .pt2, "
                   "(x, y) in [-1, 1] -> distance): adds lpips*. Skipped without.")] = None,
               fid_model: Annotated[Path | None, typer.Option(
                   envvar="EGOAVATAR_FID_MODEL", help="An FID feature network (TorchScript or .pt2, [B, 3, 299, "
                   "299] in [0, 255] -> [B, D], e.g. inception-2015-12-05.pt): adds fid*. Skipped without.")] = None,
               ) -> None:
    """PSNR/SSIM on the hold-out views (head excluded): the full pipeline (psnr, ssim), ground-truth θ through
    the avatar (*_gt_motion) and the studio's ground-truth surface (*_gt_geometry), with ms per frame; LPIPS
    and FID when their networks are given."""
    _emit(appearance_report(avatar, dataset, frames, every, log=lambda m: console.print(m, highlight=False),
                            lpips_model=lpips_model, fid_model=fid_model), json_out)


@app.command()
@handle_errors
def paper(
    subject: Annotated[str, typer.Option(help="Avatar bundle (s1, s2, s3 or a directory).")] = "s1",
    all_subjects: Annotated[bool, typer.Option("--all-subjects", help="s1, s2 and s3 (Table 3 on s1 only).")] = False,
    dataset: Annotated[Path | None, typer.Option(help="test_hmd capture (default data/SUBJECT_test_hmd).")] = None,
    json_out: JsonOpt = None,
    markdown_out: Annotated[Path | None, typer.Option("--markdown", help="Also write the tables as markdown.")] = None,
    every: Annotated[int, typer.Option(help="P2SD on every N-th frame.")] = 4,
    appearance_frames: Annotated[int, typer.Option(help="Frames rendered into the hold-out views per row.")] = 12,
    outdoor: Annotated[Path | None, typer.Option(help="An outdoor test capture (studio capture --outdoor): the "
                                                  "robustness variant, with a contact sheet next to --json.")] = None,
    prior: Annotated[str, typer.Option(help="MotionPrior before the IK: auto (the pipeline's for an upload: "
                                            "windowed), causal (a live stream's), windowed, or off (the paper's "
                                            "IK alone).")] = "auto",
) -> None:
    """The paper's Tables 2, 3 and 1 on the studio benchmark (each subject's test_hmd capture)."""
    subjects = ["s1", "s2", "s3"] if all_subjects else [subject]
    results = []
    for s in subjects:
        ds = dataset if dataset is not None and not all_subjects else Path(f"data/{s}_test_hmd")
        res = paper_tables(s, ds, every, appearance_frames, log=lambda m: console.print(m, highlight=False),
                           table3=(s == subjects[0]), prior=prior)
        res["orderings"] = orderings(res)
        if outdoor is not None and s == subjects[0]:
            sheet = (json_out.parent if json_out else Path("runs")) / f"robustness_{s}.png"
            res["robustness_outdoor"] = robustness(s, outdoor, sheet, every, appearance_frames,
                                                   log=lambda m: console.print(m, highlight=False))
        results.append(res)
    out = results[0] if len(results) == 1 else {"subjects": results}
    if markdown_out:
        markdown_out.parent.mkdir(parents=True, exist_ok=True)
        markdown_out.write_text(markdown(results))
    _emit(out, json_out)
    console.print(markdown(results), highlight=False)
