"""The paper-table composition: orderings, markdown, and clear errors (the heavy run is `make paper`)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from egoavatar.errors import InvalidInputError
from egoavatar.evaluation import ROWS, markdown, orderings, paper_tables
from egoavatar.evaluation.metrics import gradient_sums
from egoavatar.evaluation.paper import load_prior
from egoavatar.evaluation.pose import frame_clips
from egoavatar.motion_prior import ENV_SWITCH, prior_path


def result(p2sd_full: float = 1.7, psnr_gt: float = 27.0) -> dict:
    t3 = {r: {"mpjpe_cm": 3.0, "p2sd_cm": 2.0, "psnr": 25.0, "ssim": 0.9} for r in ROWS}
    t3["full"] |= {"p2sd_cm": p2sd_full}
    t3["w/o E_Reg"] |= {"mpjpe_cm": 3.5}
    t3["w/ GT motion"] |= {"mpjpe_cm": 0.0, "p2sd_cm": 1.5, "psnr": psnr_gt}
    return {"subject": "s1", "table2": {"mpjpe_cm_generic": 5.0, "mpjpe_cm_personalized": 3.7,
                                        "pa_mpjpe_cm_personalized": 3.0, "silhouette_iou": 0.9, "frames": 10},
            "table3": t3, "table1": {"full": {"psnr": 25.0, "ssim": 0.9}, "ddc_baseline": {"missing": "not trained"}}}


def test_orderings_follow_the_paper():
    assert all(orderings(result()).values())
    o = orderings(result(p2sd_full=2.5, psnr_gt=20.0))  # the EgoDeformer made it worse, GT motion not best
    assert not o["EgoDeformer lowers P2SD"] and not o["MotionDeformer lowers P2SD"]
    assert not o["GT motion is best (PSNR)"] and o["E_Reg lowers MPJPE"]


def test_markdown_has_every_table_and_row():
    md = markdown([result(), {"subject": "s2", "table2": {"missing": "no detector"}, "table1": {}}])
    for row in ROWS:
        assert f"| {row} |" in md
    assert "| s1 | 5.00 | 3.70 |" in md and "| s2 | — |" in md and "not trained" in md


def test_paper_tables_refuse_an_unfinished_dataset(tmp_path):
    with pytest.raises(InvalidInputError, match="not a finished studio dataset"):
        paper_tables("s1", tmp_path)


def test_eval_appearance_refuses_an_unfinished_dataset(tmp_path):
    from egoavatar.evaluation import appearance_report

    with pytest.raises(InvalidInputError, match="not a finished studio dataset"):
        appearance_report("s1", tmp_path)
    (tmp_path / "dataset.json").write_text("{}")  # looks finished: the bad network file is reported first
    with pytest.raises(InvalidInputError, match="no LPIPS model"):
        appearance_report("s1", tmp_path, lpips_model=tmp_path / "missing.pt")


def test_masked_psnr_ssim_excludes_the_head_and_crops_to_the_body():
    import numpy as np

    from egoavatar.evaluation.metrics import masked_psnr_ssim

    rng = np.random.default_rng(0)
    gt = rng.uniform(0, 1, (64, 64, 3)).astype(np.float32)
    body = np.zeros((64, 64), bool)
    body[20:44, 20:44] = True
    head = np.zeros((64, 64), bool)
    head[20:26, 20:44] = True
    pred = gt.copy()
    pred[head] = 0.0  # wrong only on the head: ignored
    pred[:4, :4] = 1.0  # wrong far from the body (outside the dilated box): ignored
    psnr, ssim = masked_psnr_ssim(pred, gt, body, head)
    assert psnr == pytest.approx(100.0) and ssim == pytest.approx(1.0, abs=1e-4)
    pred[30:34, 30:34] += 0.1  # wrong on the body: counted
    psnr2, ssim2 = masked_psnr_ssim(pred, gt, body, head)
    assert 30 < psnr2 < 60 and ssim2 < 1.0
    assert all(np.isnan(masked_psnr_ssim(pred, gt, np.zeros_like(body), head)))


def test_appearance_scores_lpips_and_fid_with_user_networks(tmp_path):
    """The LPIPS / FID plumbing of `eval appearance` with locally made networks (no pretrained weights here)."""
    import subprocess
    import sys
    from pathlib import Path

    import numpy as np
    import torch
    from perceptual_nets import L1Distance, TinyFeatures, save_torchscript

    from egoavatar.evaluation import appearance
    from egoavatar.training.gaussian_predictor import ViewDataset

    torch.manual_seed(0)
    save_torchscript(TinyFeatures(), tmp_path / "fid.pt")
    save_torchscript(L1Distance(), tmp_path / "lpips.pt")
    ds = tmp_path / "test"
    subprocess.run([sys.executable, "-m", "egoavatar.cli.main", "studio", "capture", "--subject", "s1", "--sequence",
                    "test_hmd", "--frames", "3", "--views", "holdout", "--size", "64", "--out", str(ds)],
                   check=True, cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True)
    data = ViewDataset(ds)
    rows = {"gt_geometry": (data.theta, data.vertices), "shifted": (data.theta, data.vertices + np.float32(0.05))}
    plain = appearance("s1", ds, rows, frames=3, data=data)
    assert set(plain["gt_geometry"]) == {"psnr", "ssim", "sharpness"}
    assert plain["gt_geometry"]["sharpness"] > plain["shifted"]["sharpness"] > 0  # 5 cm off: texture misplaced
    scored = appearance("s1", ds, rows, frames=3, data=data, lpips_model=tmp_path / "lpips.pt",
                        fid_model=tmp_path / "fid.pt")
    good, bad = scored["gt_geometry"], scored["shifted"]
    assert good["psnr"] == pytest.approx(plain["gt_geometry"]["psnr"])
    assert 0 < good["lpips"] < bad["lpips"] and np.isfinite(good["fid"]) and good["fid"] >= 0
    with pytest.raises(InvalidInputError):
        appearance("s1", ds, rows, frames=3, data=data, lpips_model=tmp_path / "missing.pt")


def test_frame_clips_follow_the_clip_spans_of_strided_and_offset_captures():
    """`eval pose`'s per-clip figures: recorded frame i shows motion frame offset + i·stride; blends are no clip's."""
    spans = [{"clip": "a", "start": 0, "frames": 10}, {"clip": "b", "start": 15, "frames": 10}]
    assert frame_clips({"clips": spans}, np.arange(0, 25, 5)) == ["a", "a", "", "b", "b"]
    strided = {"clips": spans, "stride": 4, "config": {"offset": 2}}  # motion frames 2, 6, 10, 14, 18, 22
    assert frame_clips(strided, np.arange(6)) == ["a", "a", "", "", "b", "b"]
    assert frame_clips({}, np.arange(2)) == ["", ""]


def test_the_sharpness_figure_is_one_for_the_truth_lower_for_a_blur_and_ignores_the_outline():
    yy, xx = np.mgrid[:64, :64]
    checker = np.repeat((((yy // 4) + (xx // 4)) % 2).astype(np.float32)[..., None], 3, -1)
    region = np.zeros((64, 64), bool)
    region[8:56, 8:56] = True
    inside = checker * region[..., None]  # a textured patch on black: its outline is a strong edge too
    p, g = gradient_sums(inside, inside, region)
    assert p == g > 0
    blurred = cv2.GaussianBlur(checker, (0, 0), 1.5) * region[..., None]
    p, g = gradient_sums(blurred, inside, region)
    assert 0.1 < p / g < 0.8
    flat = np.full_like(checker, 0.5) * region[..., None]  # no texture, only the outline
    p, _ = gradient_sums(flat, inside, region)
    assert p == 0.0
    with pytest.raises(InvalidInputError):
        gradient_sums(inside, inside, region[:10])


def test_geometry_evaluation_streams_the_realtime_preset_and_its_ground_truth_reference(tmp_path):
    """`eval geometry` on a θ other than the ground truth's also streams the ground-truth motion through the
    realtime EgoDeformer (the GT-motion row), and reports how many frames the preset optimised."""
    import subprocess
    import sys
    from pathlib import Path

    from egoavatar.evaluation.geometry import evaluate_geometry

    out = tmp_path / "ds"
    subprocess.run([sys.executable, "-m", "egoavatar.cli.main", "studio", "capture", "--subject", "s1", "--sequence",
                    "test_hmd", "--frames", "6", "--views", "0", "--out", str(out)],
                   check=True, cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True)
    r = evaluate_geometry("s1", out, preset_name="realtime", theta="ik-gt-noisy", every=3, mask="gt")
    e = r["presets"]["realtime"]
    assert e["frames"] == 2 and 0.0 < e["optimised_fraction"] <= 1.0  # frames scored; all 6 streamed
    assert 0 < r["p2sd_cm"]["gt_motion"] < r["p2sd_cm"]["motion_deformer+ego_deformer"] < 20
    assert 0.5 < e["silhouette_iou_after"] <= 1.0


@pytest.mark.skipif(not prior_path("windowed").is_file(), reason="no committed motion prior (make motion-prior)")
def test_the_paper_tables_default_prior_is_what_an_upload_gets(monkeypatch):
    """eval paper describes a recorded video, so by default the windowed prior (the ik stage's for uploads)."""
    assert load_prior("auto").mode == "windowed" and load_prior("causal").mode == "causal"
    assert load_prior("off") is None
    monkeypatch.setenv(ENV_SWITCH, "off")
    assert load_prior("auto") is None


@pytest.mark.slow
def test_cached_detections_belong_to_the_detector_file_that_made_them(tmp_path):
    """`eval ik`/`eval paper` reuse a capture's detections only when the same model file made them: a copy of the
    bundle with another detector (older on disk than the cache, so a newer-than-the-model rule would reuse them)
    gets its own detections."""
    import json
    import os
    import shutil

    from egoavatar.bundle import AvatarBundle, sha256_file
    from egoavatar.evaluation.detections import detector_joints
    from egoavatar.pose_detector import generic_model_path
    from egoavatar.studio.capture import CaptureConfig, capture

    ds = tmp_path / "clip"
    capture(CaptureConfig(subject="s1", sequence="prior_val", motion=["07_09"], frames=8, views="0", workers=1), ds)
    first = np.load(detector_joints("s1", ds))["joints_world"]
    np.testing.assert_array_equal(np.load(detector_joints("s1", ds))["joints_world"], first)  # reused
    other = tmp_path / "s1"
    shutil.copytree(AvatarBundle.open("s1").root, other)
    model = other / AvatarBundle.open(other).manifest["components"]["pose_detector"]["file"]
    shutil.copy(generic_model_path(), model)
    os.utime(model, (0, 0))
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["components"]["pose_detector"].update(sha256=sha256_file(model), bytes=model.stat().st_size)
    (other / "manifest.json").write_text(json.dumps(manifest))
    second = np.load(detector_joints(other, ds))["joints_world"]
    assert np.abs(second - first).max() > 1e-3
