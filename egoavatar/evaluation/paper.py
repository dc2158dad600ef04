"""The paper's tables (§6) on the studio benchmark, composed from each component's evaluation.

``paper_tables`` runs the whole method on a subject's ``test_hmd`` capture — EgoPoseDetector, IKSolver,
MotionDeformer, EgoDeformer (``realtime`` preset, the detector's silhouettes), GaussianPredictor — and
its ablations, with the same metrics as the paper:

* Table 2 shape: MPJPE (cm, camera frame, 25 joints) of the generic and the personalised detector.
* Table 3 shape (one subject): MPJPE (cm, world, after the MotionPrior and the IK; ``prior`` picks
  the prior: by default the pipeline's for a whole video, the windowed one (an upload's), ``causal`` (a live
  stream's) or ``off`` for the paper's IK alone), P2SD (cm, head excluded, to the
  full-resolution ground-truth surface) and PSNR / SSIM (hold-out views, head excluded) for
  ``w/o E_Reg``, ``w/o MotionDeformer`` (LBS), ``w/o EgoDeformer``, ``full`` and ``w/ GT motion``.
* Table 1 shape: PSNR / SSIM of the full method and of the DDC-style baseline (the same meshes,
  appearance from a view-independent dynamic texture: the bundle's ``texture_predictor``).

Everything runs on CPU; ``every`` subsamples the frames for P2SD and ``appearance_frames`` picks the
frames rendered into the hold-out views (the EgoDeformer and the IK run on every frame: both are
temporal).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from egoavatar.bundle import AvatarBundle
from egoavatar.cameras import Camera
from egoavatar.character import skeleton as S
from egoavatar.dataset import StudioDataset
from egoavatar.ego_deformer import EgoDeformerSession, body_target
from egoavatar.errors import NotFoundError
from egoavatar.evaluation.detections import detector_joints
from egoavatar.evaluation.geometry import SurfaceDistance
from egoavatar.evaluation.metrics import gradient_sums, masked_psnr_ssim
from egoavatar.evaluation.pose import eval_pose
from egoavatar.gaussian_predictor import GaussianPredictor, render_gaussians, root_position
from egoavatar.headset import ego_camera_at
from egoavatar.ik_solver import IKSolver
from egoavatar.motion_deformer import MotionDeformer
from egoavatar.motion_prior import MotionPrior, prior_enabled, prior_path, refined_confidence
from egoavatar.perceptual import fid, inception_features, load_network, lpips_distance
from egoavatar.training.gaussian_predictor import ViewDataset

Log = Callable[[str], None]
ROWS = ("w/o E_Reg", "w/o MotionDeformer", "w/o EgoDeformer", "full", "w/ GT motion")
# the θ each row runs on: the detector + IK with or without E_Reg, or the ground truth
ROW_THETA = {"w/o E_Reg": "w/o E_Reg", "w/o MotionDeformer": "full", "w/o EgoDeformer": "full", "full": "full",
             "w/ GT motion": "w/ GT motion"}


def stream_ik(
    solver, joints: np.ndarray, conf: np.ndarray,  # IKSolver, [T, 25, 3] world, [T, 25]
    prior: MotionPrior | None = None, head: np.ndarray | None = None,  # a MotionPrior and the headset poses [T, 4, 4]
    segments: list[slice] | None = None,  # stretches of continuous motion (default: one)
) -> np.ndarray:  # [T, 54]
    """θ of a whole sequence through one streaming IK session per segment (warm start and temporal term, as
    served), behind the MotionPrior when one is given."""
    if segments is not None:
        return np.concatenate([stream_ik(solver, joints[s], conf[s], prior, None if head is None else head[s])
                               for s in segments])
    if prior is not None:
        joints, conf = prior.refine(joints, conf, head), refined_confidence(conf, solver.config.min_valid_joints)
    sess = solver.session()
    return np.stack([sess.step(j, c).theta[0] for j, c in zip(joints, conf, strict=True)])


def per_segment(fn, segments: list[slice], *arrays) -> np.ndarray:
    """``fn`` over each segment's stretch of ``arrays`` (lists or arrays indexed by frame), concatenated."""
    return np.concatenate([fn(*(a[s] for a in arrays)) for s in segments])


def _ego_refine(char, vertices: np.ndarray, masks: np.ndarray, ignores: list[np.ndarray], cams: list[Camera]
                ) -> np.ndarray:
    """The realtime EgoDeformer over a whole sequence (warm start and low-pass need every frame)."""
    sess = EgoDeformerSession(char, "realtime")
    return np.stack([sess.step(v, m, c, i).vertices for v, m, i, c in zip(vertices, masks, ignores, cams, strict=True)])


def load_prior(mode: str) -> MotionPrior | None:
    """The committed MotionPrior of ``mode`` ("causal", "windowed"), or None for "off"; "auto" is the pipeline's
    for a recorded sequence, as for an upload: windowed (causal where only that is committed), none where
    EGOAVATAR_MOTION_PRIOR turns the prior off."""
    if mode == "off":
        return None
    if mode == "auto":
        if not prior_enabled():
            return None
        found = [m for m in ("windowed", "causal") if prior_path(m).is_file()]
        return MotionPrior.load(found[0]) if found else None
    return MotionPrior.load(mode)


def geometry_and_motion(avatar: str, dataset: Path, every: int = 4, log: Log = lambda m: None,
                        rows: tuple[str, ...] = ROWS, prior: str = "auto") -> dict:
    """θ, meshes and their MPJPE / P2SD for the ``rows`` of Table 3 (meshes kept for the appearance)."""
    bundle = AvatarBundle.open(avatar)
    char = bundle.character()
    data = StudioDataset(dataset)
    motion, meshes = data.motion(), data.meshes()
    T = len(motion["theta"])
    gt_joints = motion["joints_world"].astype(np.float64)
    t0 = time.perf_counter()
    det = np.load(detector_joints(avatar, dataset))
    log(f"detections: {time.perf_counter() - t0:.0f} s")
    solver = IKSolver.from_bundle(bundle)
    sources = {ROW_THETA[r] for r in rows}  # only the θ the requested rows need
    mp = load_prior(prior)
    head = motion["head_pose"]
    segs = data.segments  # a merged parted capture: each chunk its own stream
    theta = {"full": stream_ik(solver, det["joints_world"], det["confidence"], mp, head, segs)}
    if "w/o E_Reg" in sources:
        no_reg = IKSolver.from_bundle(bundle)
        no_reg.config = replace(no_reg.config, w_reg=0.0)
        theta["w/o E_Reg"] = stream_ik(no_reg, det["joints_world"], det["confidence"], mp, head, segs)
    if "w/ GT motion" in sources:
        theta["w/ GT motion"] = motion["theta"].astype(np.float64)
    log(f"IK: {time.perf_counter() - t0:.0f} s")
    mpjpe = {k: float(np.linalg.norm(solver.keypoints(th) - gt_joints, axis=-1).mean() * 100)
             for k, th in theta.items()}
    md = MotionDeformer.from_bundle(bundle, threads=1, character=char)
    md_v = {k: per_segment(md.clip, segs, th.astype(np.float32)) for k, th in theta.items()}
    ego_cams = [ego_camera_at(data.ego_camera, motion["head_pose"][t]) for t in range(T)]
    # the headset's pixels: known from the device, not detected
    ignores = [body_target(data.labels("ego", t))[1] for t in range(T)]
    masks = det["silhouette"] > 0
    verts = {"w/o EgoDeformer": md_v["full"]}
    for row in ("full", "w/o E_Reg", "w/o MotionDeformer", "w/ GT motion"):
        if row not in rows:
            continue
        # w/o MotionDeformer: LBS of the full method's θ
        base = char.pose_clip(theta["full"].astype(np.float32)) if row == "w/o MotionDeformer" else md_v[ROW_THETA[row]]
        verts[row] = per_segment(lambda *a: _ego_refine(char, *a), segs, base, masks, ignores, ego_cams)
        log(f"EgoDeformer {row}: {time.perf_counter() - t0:.0f} s")
    p2s = SurfaceDistance(data.body_faces(char), meshes["body_vertices"].shape[1])
    keep = (char.template.parts != S.PARTS.index("head")).numpy()
    frames = np.arange(0, T, every)
    body_v = meshes["body_vertices"]
    p2sd = {row: float(np.mean([p2s(verts[row][t][keep], body_v[t]).mean() for t in frames]) * 100) for row in rows}
    return {"frames": T, "p2sd_frames": len(frames), "motion_prior": mp.mode if mp else "off", "mpjpe_cm": {r: mpjpe[ROW_THETA[r]] for r in rows},
            "p2sd_cm": p2sd, "theta": {r: theta[ROW_THETA[r]] for r in rows}, "vertices": verts,
            "detector_mpjpe_world_cm": float(np.linalg.norm(det["joints_world"] - gt_joints, axis=-1).mean() * 100)}


def _require_dataset(dataset: Path, subject: str, extra: str = "") -> Path:
    hint = (f"; make it with: egoavatar studio capture --subject {subject} --sequence test_hmd{extra} --views holdout "
            f"--size 256 --out {dataset}")
    return StudioDataset(dataset, hint).root


def holdout_selection(data, frames: int) -> tuple[list[Camera], np.ndarray]:
    """The hold-out cameras of a ViewDataset (all of them when it has none) and ``frames`` evenly spread frames."""
    cams = [c for c in data.cameras if c.name.startswith("holdout")] or data.cameras
    return cams, np.linspace(0, len(data) - 1, min(frames, len(data))).round().astype(int)


def _head_zeroed(img: np.ndarray, head: np.ndarray) -> np.ndarray:
    return img * (~head)[..., None]


GARMENT_PARTS = ("torso", "left_arm", "right_arm")

PERCEPTUAL_SKIPPED = ("LPIPS and FID skipped: no --lpips-model / --fid-model given (their pretrained weights "
                      "cannot be downloaded here; see egoavatar.perceptual for the accepted files)")


def appearance(avatar: str, dataset: Path, rows: dict[str, tuple[np.ndarray, np.ndarray]], frames: int = 12,
               component: str | Path = "gaussian_predictor", timing: bool = False, data=None,
               lpips_model: Path | torch.nn.Module | None = None, fid_model: Path | torch.nn.Module | None = None
               ) -> dict[str, dict[str, float]]:
    """PSNR / SSIM on the hold-out views for each row's (θ [T, 54], vertices [T, V, 3]), and the sharpness of the
    garment's texture (Σ|∇ render| / Σ|∇ ground truth| inside the torso and arms, ``gradient_sums``); with ``timing``, also
    the mean ms of one prediction (``ms_predict``) and of one view's render (``ms_render``). ``data``: the
    dataset's ViewDataset when the caller has it open already; ``component`` a bundle component's name or an ONNX
    file (a candidate not registered yet). With user-supplied networks, also ``lpips``
    (mean over the views) and ``fid`` (rendered vs. real hold-out images), head zeroed in both."""
    bundle = AvatarBundle.open(avatar)
    if not isinstance(component, Path) and component not in bundle.manifest["components"]:
        raise NotFoundError(f"avatar {bundle.subject} has no {component}")
    lp = load_network(lpips_model, "LPIPS") if lpips_model is not None else None
    fm = load_network(fid_model, "FID") if fid_model is not None else None
    gp = GaussianPredictor(bundle.character(), component if isinstance(component, Path) else bundle.path(component))
    data = data if data is not None else ViewDataset(dataset)
    cams, idx = holdout_selection(data, frames)
    targets = {(int(f), c.name): data.image(c, int(f)) for f in idx for c in cams}
    real_feats = None
    if fm is not None:
        real_feats = inception_features(fm, [_head_zeroed(t.numpy(), h.numpy()) for t, _, h in targets.values()])
    # the textured garment (torso and arms: the pullover of every subject's clothing) for the sharpness figure
    garment_labels = [1 + S.PARTS.index(p) for p in GARMENT_PARTS]
    garment = {(int(f), c.name): np.isin(data.studio.labels(c.name, int(f)), garment_labels) for f in idx for c in cams}
    out = {}
    for row, (theta, verts) in rows.items():
        ps, ss, tp, tr, lps, fakes, sharp = [], [], [], [], [], [], np.zeros(2)
        for f in idx:
            t = time.perf_counter()
            g = gp.predict(verts[f], root_position(theta[f], gp.char))
            tp.append(time.perf_counter() - t)
            for cam in cams:
                t = time.perf_counter()
                rgb, _ = render_gaussians(g, cam)
                tr.append(time.perf_counter() - t)
                target, body, head = targets[(int(f), cam.name)]
                p, s = masked_psnr_ssim(rgb.numpy(), target.numpy(), body.numpy(), head.numpy())
                ps.append(p)
                ss.append(s)
                sharp += gradient_sums(rgb.numpy(), target.numpy(), garment[(int(f), cam.name)])
                if lp is not None:
                    lps.append(lpips_distance(lp, _head_zeroed(rgb.numpy(), head.numpy()),
                                              _head_zeroed(target.numpy(), head.numpy())))
                if fm is not None:
                    fakes.append(_head_zeroed(rgb.numpy(), head.numpy()))
        out[row] = {"psnr": float(np.nanmean(ps)), "ssim": float(np.nanmean(ss)),
                    "sharpness": float(sharp[0] / sharp[1]) if sharp[1] > 0 else float("nan")}
        if lp is not None:
            out[row]["lpips"] = float(np.mean(lps))
        if fm is not None:
            out[row]["fid"] = fid(real_feats, inception_features(fm, fakes))
        if timing:
            out[row] |= {"ms_predict": 1e3 * float(np.mean(tp)), "ms_render": 1e3 * float(np.mean(tr))}
    return out


def appearance_report(avatar: str, dataset: Path, frames: int = 40, every: int = 8, log: Log = lambda m: None,
                      lpips_model: Path | None = None, fid_model: Path | None = None) -> dict:
    """``egoavatar eval appearance``: PSNR / SSIM (hold-out views, head excluded) of the full pipeline (detector,
    IK, MotionDeformer, realtime EgoDeformer, GaussianPredictor: ``psnr``, ``ssim``), of ground-truth θ through
    the same avatar (``*_gt_motion``) and of the studio's ground-truth surface (``*_gt_geometry``: the
    appearance model alone), each with the garment's sharpness (``sharpness*``, 1 = as sharp as the ground
    truth), with the per-frame ms of prediction and rendering; LPIPS / FID with the user's
    networks (``lpips*``, ``fid*``), otherwise a ``perceptual`` note saying why they are absent."""
    dataset = _require_dataset(dataset, AvatarBundle.open(avatar).subject)
    # loaded (and a bad file reported) before the minutes of geometry, then handed on as loaded networks
    lpips_net = load_network(lpips_model, "LPIPS") if lpips_model is not None else None
    fid_net = load_network(fid_model, "FID") if fid_model is not None else None
    geo = geometry_and_motion(avatar, dataset, every, log, rows=("full", "w/ GT motion"))
    data = ViewDataset(dataset)
    rows = {"pipeline": (geo["theta"]["full"], geo["vertices"]["full"]),
            "gt_motion": (geo["theta"]["w/ GT motion"], geo["vertices"]["w/ GT motion"]),
            "gt_geometry": (data.theta, data.vertices)}
    app = appearance(avatar, dataset, rows, frames, timing=True, data=data, lpips_model=lpips_net,
                     fid_model=fid_net)
    cams, idx = holdout_selection(data, frames)
    out = {"avatar": str(avatar), "dataset": str(dataset), "frames": len(idx), "views": [c.name for c in cams]}
    for row, suffix in (("pipeline", ""), ("gt_motion", "_gt_motion"), ("gt_geometry", "_gt_geometry")):
        for metric in ("psnr", "ssim", "sharpness", "lpips", "fid"):
            if metric in app[row]:
                out[f"{metric}{suffix}"] = app[row][metric]
    if lpips_model is None or fid_model is None:
        out["perceptual"] = PERCEPTUAL_SKIPPED if lpips_model is None and fid_model is None else (
            f"{'LPIPS' if lpips_model is None else 'FID'} skipped: no model file given")
        log(out["perceptual"])
    out["ms_predict"] = float(np.mean([a["ms_predict"] for a in app.values()]))
    out["ms_render"] = float(np.mean([a["ms_render"] for a in app.values()]))
    out["mpjpe_cm"], out["p2sd_cm"] = geo["mpjpe_cm"]["full"], geo["p2sd_cm"]
    return out


def paper_tables(subject: str, dataset: Path, every: int = 4, appearance_frames: int = 12,
                 log: Log = lambda m: None, table3: bool = True, prior: str = "auto") -> dict:
    """Tables 2, 3 (when ``table3``) and 1 for one subject -> a JSON-able dict."""
    dataset = _require_dataset(dataset, subject)
    bundle = AvatarBundle.open(subject)
    comps = bundle.manifest["components"]
    out: dict = {"subject": bundle.subject, "dataset": str(dataset), "machine": "CPU", "every": every,
                 "appearance_frames": appearance_frames}
    t0 = time.perf_counter()
    if "pose_detector" in comps:
        pose = eval_pose(subject, dataset, every=1)
        out["table2"] = {k: pose[k] for k in ("mpjpe_cm_generic", "mpjpe_cm_personalized", "pa_mpjpe_cm_personalized",
                                               "silhouette_iou", "frames")}
        log(f"table 2: {out['table2']} ({time.perf_counter() - t0:.0f} s)")
    else:
        out["table2"] = {"missing": "no personalised pose_detector in the bundle"}
    needed = {"pose_detector", "ik", "motion_deformer", "gaussian_predictor"}
    if not needed <= set(comps):
        out["table3"] = out["table1"] = {"missing": f"bundle lacks {sorted(needed - set(comps))}"}
        return out

    geo = geometry_and_motion(subject, dataset, every, log, prior=prior)
    out["motion_prior"] = geo["motion_prior"]
    rows = ROWS if table3 else ("full",)
    data = ViewDataset(dataset)  # read once for both appearance models
    app = appearance(subject, dataset, {r: (geo["theta"][r], geo["vertices"][r]) for r in rows}, appearance_frames,
                     data=data)
    log(f"appearance: {app} ({time.perf_counter() - t0:.0f} s)")
    if table3:
        out["table3"] = {r: {"mpjpe_cm": geo["mpjpe_cm"][r], "p2sd_cm": geo["p2sd_cm"][r], **app[r]} for r in ROWS}
        out["table3_detector_mpjpe_world_cm"] = geo["detector_mpjpe_world_cm"]
    out["table1"] = {"full": app["full"]}
    if "texture_predictor" in comps:
        out["table1"]["ddc_baseline"] = appearance(subject, dataset, {"full": (geo["theta"]["full"],
                                                                               geo["vertices"]["full"])},
                                                   appearance_frames, component="texture_predictor",
                                                   data=data)["full"]
    else:
        out["table1"]["ddc_baseline"] = {"missing": "no texture_predictor (DDC-style baseline) in the bundle"}
    out["seconds"] = time.perf_counter() - t0
    return out


def robustness(subject: str, dataset: Path, contact_sheet: Path | None = None, every: int = 4,
               appearance_frames: int = 12, log: Log = lambda m: None) -> dict:
    """The full method on an outdoor test capture (paper §6.5): the same metrics, and a contact sheet
    (ego input | a hold-out view | our render of it) for a qualitative look."""
    dataset = _require_dataset(dataset, subject, " --outdoor")
    geo = geometry_and_motion(subject, dataset, every, log, rows=("full",))
    app = appearance(subject, dataset, {"full": (geo["theta"]["full"], geo["vertices"]["full"])}, appearance_frames)
    out = {"dataset": str(dataset), "mpjpe_cm": geo["mpjpe_cm"]["full"], "p2sd_cm": geo["p2sd_cm"]["full"],
           **app["full"]}
    if contact_sheet is not None:
        out["contact_sheet"] = str(_contact_sheet(subject, dataset, geo, Path(contact_sheet)))
    return out


def _contact_sheet(subject: str, dataset: Path, geo: dict, path: Path, frames: int = 4) -> Path:
    gp = GaussianPredictor.from_bundle(AvatarBundle.open(subject))
    data = ViewDataset(dataset)
    cam = next((c for c in data.cameras if c.name.startswith("holdout")), data.cameras[0])
    rows = []
    for f in np.linspace(0, len(data) - 1, frames).round().astype(int):
        ego = data.studio.image("ego", f)[:, :, ::-1]  # BGR, as cv2 writes the sheet
        gt = data.studio.image(cam.name, f)[:, :, ::-1]
        g = gp.predict(geo["vertices"]["full"][f], root_position(geo["theta"]["full"][f], gp.char))
        rgb, _ = render_gaussians(g, cam)
        ours = (rgb.numpy()[:, :, ::-1] * 255).astype(np.uint8)
        h = gt.shape[0]
        ego = cv2.resize(ego, (int(ego.shape[1] * h / ego.shape[0]), h))
        rows.append(np.concatenate([ego, gt, ours], 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(rows, 0))
    return path


def orderings(t: dict) -> dict[str, bool]:
    """The paper's orderings that a result must reproduce (Tables 2 and 3)."""
    o = {}
    if "mpjpe_cm_personalized" in t.get("table2", {}):
        o["personalisation lowers MPJPE"] = t["table2"]["mpjpe_cm_personalized"] < t["table2"]["mpjpe_cm_generic"]
    t3 = t.get("table3", {})
    if "full" in t3:
        o["E_Reg lowers MPJPE"] = t3["full"]["mpjpe_cm"] < t3["w/o E_Reg"]["mpjpe_cm"]
        o["MotionDeformer lowers P2SD"] = t3["full"]["p2sd_cm"] < t3["w/o MotionDeformer"]["p2sd_cm"]
        o["EgoDeformer lowers P2SD"] = t3["full"]["p2sd_cm"] < t3["w/o EgoDeformer"]["p2sd_cm"]
        o["GT motion is best (P2SD)"] = all(t3["w/ GT motion"]["p2sd_cm"] <= t3[r]["p2sd_cm"] for r in ROWS)
        o["GT motion is best (PSNR)"] = all(t3["w/ GT motion"]["psnr"] >= t3[r]["psnr"] for r in ROWS)
    return o


def markdown(results: list[dict]) -> str:
    """The tables as markdown, in the paper's shapes."""
    lines = ["**Table 2 shape** — detector MPJPE (cm) before / after personalisation", "",
             "| subject | generic | personalised | PA-MPJPE personalised | silhouette IoU |", "|---|---|---|---|---|"]
    for r in results:
        t2 = r["table2"]
        if "missing" in t2:
            lines.append(f"| {r['subject']} | — | — | — | — ({t2['missing']}) |")
        else:
            lines.append(f"| {r['subject']} | {t2['mpjpe_cm_generic']:.2f} | {t2['mpjpe_cm_personalized']:.2f} | "
                         f"{t2['pa_mpjpe_cm_personalized']:.2f} | {t2['silhouette_iou']:.3f} |")
    for r in results:
        t3 = r.get("table3", {})
        if "full" not in t3:
            continue
        lines += ["", f"**Table 3 shape** — ablations, {r['subject']}", "",
                  "| | MPJPE (cm) | P2SD (cm) | PSNR (dB) | SSIM |", "|---|---|---|---|---|"]
        for row in ROWS:
            x = t3[row]
            lines.append(f"| {row} | {x['mpjpe_cm']:.2f} | {x['p2sd_cm']:.3f} | {x['psnr']:.2f} | {x['ssim']:.4f} |")
    lines += ["", "**Table 1 shape** — appearance (hold-out views, head excluded)", "",
              "| subject | method | PSNR (dB) | SSIM |", "|---|---|---|---|"]
    for r in results:
        for name, x in r.get("table1", {}).items():
            if isinstance(x, dict) and "psnr" in x:
                lines.append(f"| {r['subject']} | {name} | {x['psnr']:.2f} | {x['ssim']:.4f} |")
            elif isinstance(x, dict):
                lines.append(f"| {r['subject']} | {name} | — | — ({x.get('missing', '')}) |")
    for r in results:
        if "robustness_outdoor" in r:
            x = r["robustness_outdoor"]
            lines += ["", f"**Robustness (§6.5 shape)** — full method, outdoor test capture, {r['subject']}", "",
                      "| MPJPE (cm) | P2SD (cm) | PSNR (dB) | SSIM |", "|---|---|---|---|",
                      f"| {x['mpjpe_cm']:.2f} | {x['p2sd_cm']:.3f} | {x['psnr']:.2f} | {x['ssim']:.4f} |"]
    return "\n".join(lines) + "\n"
