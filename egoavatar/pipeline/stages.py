"""The four paper stages as pipeline stage objects (thin wiring around the domain modules).

Models are loaded once per process from the avatar bundles, several avatars per process with an
LRU bound. Per-session state (IK, geometry) is plain data, so the transport can keep it in Redis.
"""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from threadpoolctl import threadpool_limits

from egoavatar.bundle import AvatarBundle
from egoavatar.cameras import Camera
from egoavatar.character import skeleton as S
from egoavatar.ego_deformer import EgoDeformerSession
from egoavatar.errors import InvalidInputError, NotFoundError
from egoavatar.gaussian_predictor import GaussianPredictor, render_gaussians_views, root_position, without_head
from egoavatar.headset import ego_camera_at, headset_camera
from egoavatar.ik_solver import IKSessionState, IKSolver
from egoavatar.lru import LRU
from egoavatar.motion_deformer import MotionDeformer
from egoavatar.motion_prior import (
    EuroState,
    MotionPrior,
    PriorState,
    blend_refined,
    prior_enabled,
    prior_path,
    refine_clip,
    refined_confidence,
)
from egoavatar.pipeline import state_codec
from egoavatar.pipeline.messages import matrix, next_header, pack_floats
from egoavatar.pipeline.registry import stage_spec
from egoavatar.pipeline.stage import Stage
from egoavatar.pose_detector import EgoPoseDetector
from egoavatar.splatting import save_ply, set_kernel_parallelism
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.views import camera_from_proto

MAX_IMAGE_PIXELS = 4096 * 4096
AVATAR_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class AvatarCache:
    """Loaded avatars, least recently used first out.

    Frames name their avatar; off the wire only a bundle name is accepted (``s1``), never a path, so a
    message cannot point a worker at an arbitrary directory. ``allow_paths`` is for the embedded
    pipeline, whose caller (``egoavatar run --avatar DIR``) is the machine's own user.
    """

    def __init__(self, loader, max_items: int = 4, allow_paths: bool = False):
        self.loader, self.allow_paths = loader, allow_paths
        self.items = LRU(max_items)

    def get(self, name: str):
        if not name:
            raise InvalidInputError("frame names no avatar")
        if not self.allow_paths and (not AVATAR_NAME.fullmatch(name) or ".." in name):
            raise InvalidInputError(f"avatar {name[:80]!r} is not a bundle name (letters, digits, '_', '-', '.')")
        return self.items.get_or_load(name, self.loader)


def decode_image(data: bytes, encoding: str, width: int, height: int) -> np.ndarray:
    """-> RGB uint8 [H, W, 3]; clear errors for undecodable data or sizes that disagree."""
    if width * height > MAX_IMAGE_PIXELS or width <= 0 or height <= 0:
        raise InvalidInputError(f"image size {width}×{height} is out of range")
    if encoding in ("jpeg", "jpg", "png"):
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise InvalidInputError(f"cannot decode the {encoding} image ({len(data)} bytes)")
        img = img[:, :, ::-1]
    elif encoding == "raw_rgb8":
        if len(data) != width * height * 3:
            raise InvalidInputError(f"raw_rgb8 image has {len(data)} bytes, expected {width * height * 3}")
        img = np.frombuffer(data, np.uint8).reshape(height, width, 3)
    else:
        raise InvalidInputError(f"unknown image encoding {encoding!r} (jpeg, png, raw_rgb8)")
    if img.shape[:2] != (height, width):
        raise InvalidInputError(f"image is {img.shape[1]}×{img.shape[0]} but the frame says {width}×{height}")
    return np.ascontiguousarray(img)


def check_views(header: pb.FrameHeader) -> list[Camera]:
    """The frame's requested output views as cameras; checked at the first stage so that a bad request
    fails before any model runs."""
    if not header.views:
        raise InvalidInputError("the frame requests no views")
    return [camera_from_proto(vc) for vc in header.views]


def _bundle(name: str) -> AvatarBundle:
    try:
        return AvatarBundle.open(name)
    except NotFoundError:
        raise
    except Exception as exc:
        raise NotFoundError(f"avatar {name!r} cannot be loaded: {exc}") from None


# ----------------------------------------------------------------------------- pose
class PoseStage(Stage, stage="pose"):

    def __init__(self, max_avatars: int = 4, ort_threads: int = 1, allow_paths: bool = False,
                 flip_test: bool | None = None):
        def load(name: str):
            b = _bundle(name)
            return EgoPoseDetector(b.path("pose_detector"), threads=ort_threads, flip_test=flip_test)

        self.models = AvatarCache(load, max_avatars, allow_paths)

    def process(self, msg: pb.EgoFrame, state=None):
        det_model = self.models.get(msg.header.avatar)
        check_views(msg.header)
        h = msg.header
        img = decode_image(msg.image, msg.encoding, h.image_width, h.image_height)
        cam = headset_camera(h.image_width, h.image_height, h.camera_to_world)
        det = det_model.detect(img, cam, cam.camera_to_world)
        out = pb.PoseDetections()
        out.header.CopyFrom(next_header(msg))
        out.joints_camera[:] = pack_floats(det.joints_cam)
        out.joints_world[:] = pack_floats(det.joints_world)
        out.confidence[:] = pack_floats(det.confidence)
        _, png = cv2.imencode(".png", (np.clip(det.silhouette, 0, 1) * 255).astype(np.uint8))
        out.silhouette = png.tobytes()
        return out, None


# ----------------------------------------------------------------------------- IK
state_codec.register(PriorState)
state_codec.register(EuroState)


state_codec.register(IKSessionState)


@state_codec.register
@dataclass
class WindowedState:
    """An upload's windowed-prior memory: the last frames' detections (as many as the prior reads behind a
    frame) and the blended, not yet filtered, refinements of the frames the temporal filter still reads."""

    seqs: list = field(default_factory=list)  # the detections' frame numbers, oldest first
    joints: list = field(default_factory=list)  # [25, 3] world joints per frame
    conf: list = field(default_factory=list)  # [25]
    head: list = field(default_factory=list)  # [4, 4]
    blended: dict = field(default_factory=dict)  # frame number -> [25, 3]


@state_codec.register
@dataclass
class IKState:
    """The ik stage's session state: the IK session's, the causal MotionPrior's window (None: no prior, or
    the first frame) and, for uploads, the windowed prior's memory."""

    session: IKSessionState | None = None
    prior: PriorState | None = None
    windowed: WindowedState | None = None


class IKStage(Stage, stage="ik"):
    """The MotionPrior (unless ``EGOAVATAR_MOTION_PRIOR=off``), then the IKSolver. Live streams get the causal
    prior; uploads (LOSSLESS, their length in the header) the windowed one, which reads ``reach`` frames ahead:
    a runner that can show the stage the session's next frames calls ``process_ahead``, one that cannot
    (``process``) gets the causal prior."""

    def __init__(self, max_avatars: int = 4, allow_paths: bool = False, motion_prior: bool | None = None,
                 windowed_prior: bool | None = None, **_):
        self.solvers = AvatarCache(lambda name: IKSolver.from_bundle(_bundle(name)), max_avatars, allow_paths)
        # default: the committed priors unless EGOAVATAR_MOTION_PRIOR=off (a tree without them runs the paper's IK)
        use = prior_enabled() and prior_path("causal").is_file() if motion_prior is None else motion_prior
        self.prior = MotionPrior.load("causal") if use else None
        use_w = use and prior_path("windowed").is_file() if windowed_prior is None else use and windowed_prior
        self.windowed = MotionPrior.load("windowed") if use_w else None

    def _windowed_for(self, msg: pb.PoseDetections) -> bool:
        h = msg.header
        return self.windowed is not None and h.flow != pb.LIVE and h.stream_frames > 0

    def lookahead(self, msg: pb.PoseDetections) -> int | None:
        if not self._windowed_for(msg):
            return None
        return max(0, min(self.windowed.reach[1], int(msg.header.stream_frames) - 1 - int(msg.header.seq)))

    def process(self, msg: pb.PoseDetections, state: IKState | None):
        return self._solve(msg, state, None)

    def process_ahead(self, msg: pb.PoseDetections, state: IKState | None, future: list):
        return self._solve(msg, state, list(future) if self._windowed_for(msg) else None)

    def _solve(self, msg: pb.PoseDetections, state: IKState | None, future: list | None):
        solver = self.solvers.get(msg.header.avatar)
        joints, conf = _detections(msg)
        st = state or IKState()
        prior_state, windowed = st.prior, st.windowed
        if future is not None and self.windowed is not None:
            raw = conf
            joints, windowed = self._windowed(msg, joints, conf, future, st.windowed or WindowedState())
            conf = refined_confidence(raw, solver.config.min_valid_joints)
        elif self.prior is not None:
            joints, prior_state = self.prior.step(st.prior or PriorState(), joints, conf, matrix(msg.header.camera_to_world))
            conf = refined_confidence(conf, solver.config.min_valid_joints)
        sess = solver.session().restore(st.session)
        res = sess.step(joints, conf)
        out = pb.Motion(flags=int(res.flags[0]), silhouette=msg.silhouette)
        out.header.CopyFrom(next_header(msg))
        out.theta[:] = pack_floats(res.theta[0])
        return out, IKState(sess.state(), prior_state, windowed)

    def _windowed(self, msg, joints, conf, future: list, ws: WindowedState) -> tuple[np.ndarray, WindowedState]:
        """This frame's windowed refinement from the remembered frames behind it and ``future`` ahead of it:
        the whole clip's ``MotionPrior.refine`` exactly, at about one window a frame (the blended refinements
        the temporal filter reads are kept)."""
        prior, seq = self.windowed, int(msg.header.seq)
        behind, r = prior.reach[0], prior.filter_radius  # frames read behind; the temporal filter's radius
        head = matrix(msg.header.camera_to_world)
        seqs, J, C, H = list(ws.seqs), list(ws.joints), list(ws.conf), list(ws.head)
        seqs.append(seq), J.append(joints), C.append(conf), H.append(head)
        last = (seq, joints, conf, head)
        for k, m in enumerate(future):
            if m is not None:
                try:
                    jj, cc = _detections(m)
                    last = (seq + 1 + k, jj, cc, matrix(m.header.camera_to_world))
                except InvalidInputError:
                    m = None
            if m is None:  # failed upstream: no detections, the headset where it was last
                last = (seq + 1 + k, np.full_like(joints, np.nan), np.zeros_like(conf), last[3])
            seqs.append(last[0]), J.append(last[1]), C.append(last[2]), H.append(last[3])
        centre = len(ws.seqs)
        J, C, H = np.stack(J), np.stack(C), np.stack(H)
        if not np.isfinite(H).all():
            raise InvalidInputError("the windowed motion prior needs the tracked headset pose of every frame")
        frames = np.arange(max(0, centre - r), min(len(seqs), centre + r + 1))
        blended = dict(ws.blended)
        todo = [f for f in frames if seqs[f] not in blended]
        if todo:
            out = refine_clip(prior.run_windows, J, C, H, prior.window, prior.ref, frames=np.asarray(todo))
            for f, b in zip(todo, blend_refined(out, J[todo], C[todo], prior.weights), strict=True):
                blended[seqs[f]] = b
        refined = prior.filter(np.stack([blended[seqs[f]] for f in frames]))[centre - frames[0]]
        lo = max(0, centre + 1 - behind)  # what the next frame reads behind it: up to and including this one
        nxt = WindowedState(seqs[lo:centre + 1], list(J[lo:centre + 1]), list(C[lo:centre + 1]),
                            list(H[lo:centre + 1]), {q: b for q, b in blended.items() if q > seq - r})
        return refined, nxt


def _detections(msg: pb.PoseDetections) -> tuple[np.ndarray, np.ndarray]:  # -> joints [25, 3], conf [25]
    joints = np.asarray(msg.joints_world, dtype=np.float64)
    conf = np.asarray(msg.confidence, dtype=np.float64)
    if joints.size != S.NUM_KEYPOINTS * 3 or conf.size != S.NUM_KEYPOINTS:
        raise InvalidInputError(f"detections need 25 joints and 25 confidences, got {joints.size // 3} and {conf.size}")
    return joints.reshape(S.NUM_KEYPOINTS, 3), conf


# ----------------------------------------------------------------------------- geometry
@state_codec.register
@dataclass
class GeometryState:
    history: list = field(default_factory=list)  # θ of the previous frames (MotionDeformer window)
    refine: Any = None  # the EgoDeformer's per-session state (MLP weights, low-pass filter)


class GeometryStage(Stage, stage="geometry"):

    def __init__(self, max_avatars: int = 4, ort_threads: int = 1, allow_paths: bool = False, **_):
        def load(name: str):
            b = _bundle(name)
            char = b.character()
            md = None
            if "motion_deformer" in b.manifest["components"]:
                md = MotionDeformer.from_bundle(b, threads=ort_threads, character=char)
            return char, md

        self.models = AvatarCache(load, max_avatars, allow_paths)
        self._sessions: dict = {}  # (avatar, preset) -> an EgoDeformerSession reused for its operators

    def process(self, msg: pb.Motion, state: GeometryState | None):
        char, md = self.models.get(msg.header.avatar)
        theta = np.asarray(msg.theta, dtype=np.float32)
        if theta.shape != (S.NUM_DOF,) or not np.isfinite(theta).all():
            raise InvalidInputError("motion needs 54 finite DoFs")
        st = state or GeometryState()
        st.history = ([*st.history, theta] if st.history else [theta] * 3)[-3:]
        if md is not None:
            verts = md(np.stack(st.history))["vertices"][0]
        else:  # the avatar has no MotionDeformer: linear blend skinning of the template (eq. 1, α = I, t = d = 0)
            with torch.no_grad():
                verts = char.pose(torch.from_numpy(theta)[None])[0].numpy()
        if msg.silhouette:
            verts, st.refine = self._refine(char, verts, msg, st.refine)
        out = pb.DeformedMesh(vertices=np.asarray(verts, dtype="<f4").tobytes(), num_vertices=len(verts))
        out.header.CopyFrom(next_header(msg))
        out.theta[:] = list(msg.theta)
        return out, st

    def _refine(self, char, verts, msg, refine_state):
        """EgoDeformer against the detector's silhouette; its per-session state is plain data (MLP and
        Adam state dicts, the low-pass filter's value), so any replica can continue the session."""
        mask = cv2.imdecode(np.frombuffer(msg.silhouette, np.uint8), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise InvalidInputError("silhouette is not a decodable PNG")
        cam = headset_camera(msg.header.image_width, msg.header.image_height, msg.header.camera_to_world)
        preset = msg.header.preset or "realtime"
        key = (msg.header.avatar, preset)
        sess = self._sessions.get(key)
        if sess is None:
            sess = self._sessions[key] = EgoDeformerSession(char, preset)
        res = sess.restore(refine_state).step(verts, mask, ego_camera_at(cam, cam.camera_to_world))
        return res.vertices, sess.state()


# ----------------------------------------------------------------------------- render
class RenderStage(Stage, stage="render"):

    def __init__(self, max_avatars: int = 4, ort_threads: int = 1, allow_paths: bool = False, **_):
        # per preset: the realtime preset runs the bundle's int8 GaussianPredictor where it has one
        self.models = {preset: AvatarCache(partial(self._load, preset=preset, threads=ort_threads), max_avatars,
                                           allow_paths) for preset in ("realtime", "quality")}

    @staticmethod
    def _load(name: str, preset: str, threads: int) -> GaussianPredictor:
        return GaussianPredictor.from_bundle(_bundle(name), threads=threads, preset=preset)

    def process(self, msg: pb.DeformedMesh, state=None):
        preset = msg.header.preset or "realtime"
        if preset not in self.models:
            raise InvalidInputError(f"preset must be realtime or quality, got {preset!r}")
        gp = self.models[preset].get(msg.header.avatar)
        cams = check_views(msg.header)
        n = msg.num_vertices
        if len(msg.vertices) != n * 12:
            raise InvalidInputError(f"mesh has {len(msg.vertices)} bytes for {n} vertices")
        verts = np.frombuffer(msg.vertices, dtype="<f4").reshape(n, 3).copy()
        theta = np.asarray(msg.theta, dtype=np.float32)
        root = root_position(theta, gp.char) if theta.size == S.NUM_DOF else verts.mean(0)
        g = gp.predict(verts, root)
        out = pb.RenderedFrame(vertices=msg.vertices, num_vertices=n)
        out.header.CopyFrom(next_header(msg))
        out.theta[:] = list(msg.theta)
        if "gaussians" in msg.header.outputs:
            out.gaussians_ply = gaussians_ply_bytes(g)
        # the headset's own camera sits inside the wearer's head: it sees the Gaussians without the head's
        ego = [i for i, cam in enumerate(cams) if cam.name == "ego"]
        rest = [i for i, cam in enumerate(cams) if cam.name != "ego"]
        images = dict(zip(rest, render_gaussians_views(g, [cams[i] for i in rest]), strict=True))
        if ego:
            images.update(zip(ego, render_gaussians_views(without_head(g, gp.table), [cams[i] for i in ego]),
                              strict=True))
        for i, cam in enumerate(cams):
            _, jpg = cv2.imencode(".jpg", (images[i][0].detach().numpy()[:, :, ::-1] * 255).astype(np.uint8))
            out.views.add(name=cam.name, image=jpg.tobytes(), encoding="jpeg", width=cam.width, height=cam.height)
        return out, None


def gaussians_ply_bytes(g: dict) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "g.ply"
        save_ply(path, g["means"].detach(), g["quats"].detach(), g["scales"].detach(), g["opacities"].detach(),
                 g["sh"].detach())
        return path.read_bytes()


def single_threaded_kernels() -> None:
    """numpy's BLAS (OpenBLAS) and the splatting kernels on one thread each in this process. The stages' products
    are small (DeltaNet's [V, 16] layers, the IK's normal equations) and so are their renders; a second BLAS or
    numba thread takes a core that ONNX Runtime or the next stage wants, and spins on it after each call
    (docs/BENCHMARKS.md, issue #25). A process that runs stages runs them this way."""
    threadpool_limits(1, user_api="blas")
    set_kernel_parallelism(False)


def make_stage(name: str, **kw) -> Stage:
    """The stage object of the registry's stage ``name`` (keyword arguments: its constructor's); the process's
    BLAS and splatting kernels become single-threaded (``single_threaded_kernels``)."""
    classes = {c.name: c for c in (PoseStage, IKStage, GeometryStage, RenderStage)}
    single_threaded_kernels()
    return classes[stage_spec(name).name](**kw)
