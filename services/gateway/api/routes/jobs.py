"""/v1/jobs: upload a video, follow the job, fetch its results."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from pydantic import BaseModel

from egoavatar.errors import InvalidInputError, NotFoundError
from services.gateway.api.deps import AUTH_RESPONSES, GatewayDep, StoreDep, TenantDep, responses
from services.gateway.artifacts import gaussians_ply, mesh_glb, motion_bvh
from services.gateway.context import Gateway
from services.gateway.core.metrics import UPLOAD_BYTES
from services.gateway.jobs import Job, JobStore, require_done
from services.gateway.media import Form, probe_video, read_form, read_head_pose, remove_tree
from services.gateway.views import NAMED_VIEWS, parse_views

router = APIRouter(prefix="/jobs", tags=["jobs"])
FILE_FIELDS = {"video", "head_pose"}
TEXT_FIELDS = {"avatar", "views", "preset", "outputs"}
OUTPUTS = ("gaussians",)
ERRORS = responses(e404="no such job for this tenant")

UPLOAD_BODY = {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
    "type": "object", "required": ["video"], "properties": {
        "video": {"type": "string", "format": "binary",
                  "description": "The egocentric fisheye video: MP4, MOV or MKV (H.264, HEVC, VP9, AV1, ...)."},
        "head_pose": {"type": "string", "format": "binary",
                      "description": "Optional head-pose track: head_pose.csv (frame,tx,ty,tz,qw,qx,qy,qz; camera-to-world, "
                                     "metres) or JSON (a list of 16-number camera_to_world matrices or {t, q} objects). "
                                     "Without it a static head pose is assumed."},
        "avatar": {"type": "string", "default": "s1", "description": "Avatar name (GET /v1/avatars)."},
        "views": {"type": "string", "default": "front",
                  "description": f"Named views ({', '.join(NAMED_VIEWS)}; comma-separated) or a JSON list of virtual cameras "
                                 "{name, model, width, height, K, D, world_to_camera}."},
        "preset": {"type": "string", "enum": ["realtime", "quality"], "default": "realtime"},
        "outputs": {"type": "string", "default": "",
                    "description": "Extra per-frame outputs: 'gaussians' keeps each frame's predicted 3DGS PLY "
                                   "(large; without it /gaussians/{seq}.ply is made from the frame's mesh)."}}}}}}}


class JobCreated(BaseModel):
    id: str
    state: str


class JobStatus(BaseModel):
    id: str
    state: str  # queued | running | done | failed
    frames_done: int
    frames_total: int
    created: float
    started: float | None
    finished: float | None
    avatar: str
    views: list[str]
    preset: str
    fps: float | None
    video: dict[str, Any]
    head_pose: str
    timings: dict[str, Any]  # per-stage span statistics from the frames' traces
    outputs: list[str]
    motion: str | None  # pipeline | partial | rest-pose (the results carried no θ)
    error: str | None


def _validate(gw: Gateway, tenant: str, job_id: str, form: Form, d: Path) -> Job:
    s = gw.settings
    unknown = set(form.fields) - TEXT_FIELDS
    if unknown:
        raise InvalidInputError(f"unknown form field(s) {', '.join(sorted(unknown))}; "
                                f"fields are {', '.join(sorted(FILE_FIELDS | TEXT_FIELDS))}")
    if "video" not in form.files or form.files["video"].size == 0:
        raise InvalidInputError("missing file field 'video' (an MP4, MOV or MKV file)")
    avatar = form.fields.get("avatar", "").strip() or "s1"
    gw.check_avatar(avatar)
    preset = form.fields.get("preset", "").strip() or "realtime"
    if preset not in ("realtime", "quality"):
        raise InvalidInputError(f"preset must be realtime or quality, got {preset!r}")
    spec = parse_views(form.fields.get("views"), s.max_views, s.max_view_pixels)
    outputs = [o.strip() for o in form.fields.get("outputs", "").split(",") if o.strip()]
    if set(outputs) - set(OUTPUTS):
        raise InvalidInputError(f"outputs may be {', '.join(OUTPUTS)}, got {form.fields['outputs']!r}")
    info = probe_video(form.files["video"].path, max_width=s.max_width, max_height=s.max_height, max_fps=s.max_fps,
                       max_duration_s=s.max_duration_s, codecs=s.codec_set)
    if "head_pose" in form.files and form.files["head_pose"].size:
        poses, head = read_head_pose(form.files["head_pose"].path, info.frames), "track"
    else:
        poses, head = np.broadcast_to(gw.characters.static_head_pose(avatar), (info.frames, 4, 4)), "static"
    if "ego" in spec.named:  # the headset camera model needs the video's aspect ratio (fails early, as 422)
        spec.cameras_for(0, np.zeros(3), poses[0], (info.width, info.height))
    np.save(d / "head_pose.npy", np.ascontiguousarray(poses))
    return Job(id=job_id, tenant=tenant, frames_total=info.frames, avatar=avatar, views=spec.to_json(), preset=preset,
               video=json.dumps(info.to_json()), head_pose=head, outputs=",".join(dict.fromkeys(outputs)))


@router.post("", status_code=202, summary="Submit a video", openapi_extra=UPLOAD_BODY, responses=responses(
    e408="the upload stalled (no data for upload_read_timeout_s)", e413="upload over the size limit",
    e415="not a supported video", e422="invalid video, head pose, avatar, views or preset"))
async def create_job(request: Request, response: Response, gw: GatewayDep, tenant: TenantDep) -> JobCreated:
    """Stream the multipart upload to disk, validate it and queue the job; 202 with its id."""
    gw.check_available()
    job_id = JobStore.new_id()
    d = gw.runner.job_dir(job_id)
    try:
        form = await read_form(request.headers.get("content-type"), request.headers.get("content-length"),
                               request.stream(), d, FILE_FIELDS, gw.settings.max_upload_bytes,
                               gw.settings.upload_read_timeout_s)
        UPLOAD_BYTES.inc(sum(f.size for f in form.files.values()))
        job = await run_in_threadpool(_validate, gw, tenant, job_id, form, d)
        await run_in_threadpool(gw.store.create, job)
    except BaseException:
        remove_tree(d)
        raise
    gw.runner.enqueue(job_id)
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    return JobCreated(id=job_id, state="queued")


@router.get("", summary="List this tenant's jobs", responses=AUTH_RESPONSES)
def list_jobs(store: StoreDep, tenant: TenantDep) -> list[JobStatus]:
    return [JobStatus(**j.public()) for j in store.list(tenant)]


@router.get("/{job_id}", summary="Job state, progress and per-stage timings", responses=ERRORS)
def get_job(job_id: str, store: StoreDep, tenant: TenantDep) -> JobStatus:
    return JobStatus(**store.get(tenant, job_id).public())


@router.delete("/{job_id}", status_code=204, summary="Cancel a job and delete it with its files", responses=ERRORS)
def delete_job(job_id: str, gw: GatewayDep, tenant: TenantDep) -> Response:
    job = gw.store.get(tenant, job_id)
    if not gw.store.delete(job):  # else the runner (on whichever gateway) notices, stops and removes the files
        remove_tree(gw.runner.job_dir(job_id))
    return Response(status_code=204)


DONE = responses(e404="no such job for this tenant", e409="the job is not done (yet)")


def _done_job(gw: Gateway, tenant: str, job_id: str) -> tuple[Job, Path]:
    job = gw.store.get(tenant, job_id)
    require_done(job)
    return job, gw.runner.job_dir(job_id)


@router.get("/{job_id}/video", summary="The rendered video (MP4, one frame per input frame, views side by side)",
            response_class=FileResponse, responses={**DONE, 200: {"content": {"video/mp4": {}}}})
def get_video(job_id: str, gw: GatewayDep, tenant: TenantDep) -> FileResponse:
    _, d = _done_job(gw, tenant, job_id)
    return FileResponse(d / "result.mp4", media_type="video/mp4", filename=f"{job_id}.mp4")


@router.get("/{job_id}/frames/{seq}", summary="One rendered frame (JPEG); available while the job runs",
            response_class=FileResponse, responses={**ERRORS, 200: {"content": {"image/jpeg": {}}}})
def get_frame(job_id: str, seq: int, gw: GatewayDep, tenant: TenantDep,
              view: Annotated[str | None, Query(description="view name (default: the first)")] = None) -> FileResponse:
    job = gw.store.get(tenant, job_id)
    names = job.public()["views"]
    name = view or names[0]
    if name not in names:
        raise NotFoundError(f"job {job_id} has no view {name!r}; views: {', '.join(names)}")
    if not 0 <= seq < job.frames_total:
        raise NotFoundError(f"frame {seq} does not exist (the job has frames 0..{job.frames_total - 1})")
    path = gw.runner.job_dir(job_id) / "frames" / f"{seq:06d}_{name}.jpg"
    if not path.is_file():
        raise NotFoundError(f"frame {seq} is not rendered yet (job {job.state}, {job.frames_done}/{job.frames_total})")
    return FileResponse(path, media_type="image/jpeg")


def _source(job: Job, source: str | None = None) -> dict[str, str]:
    return {"X-Egoavatar-Motion": job.motion or "unknown", **({"X-Egoavatar-Source": source} if source else {})}


@router.get("/{job_id}/motion.bvh", summary="The solved motion θ as BVH (rest pose where the stages returned no θ)",
            response_class=FileResponse, responses={**DONE, 200: {"content": {"text/plain": {}}}})
async def get_bvh(job_id: str, gw: GatewayDep, tenant: TenantDep) -> FileResponse:
    job, d = await run_in_threadpool(_done_job, gw, tenant, job_id)
    fps = float(json.loads(job.video)["fps"])
    path = await run_in_threadpool(lambda: motion_bvh(d, gw.characters.get(job.avatar), fps))
    return FileResponse(path, media_type="text/plain", filename=f"{job_id}.bvh", headers=_source(job))


@router.get("/{job_id}/mesh/{seq}.glb", summary="Frame seq's deformed avatar mesh (glTF binary)",
            response_class=FileResponse, responses={**DONE, 200: {"content": {"model/gltf-binary": {}}}})
async def get_mesh(job_id: str, seq: int, gw: GatewayDep, tenant: TenantDep) -> FileResponse:
    job, d = await run_in_threadpool(_done_job, gw, tenant, job_id)
    path, source = await run_in_threadpool(lambda: mesh_glb(d, gw.characters.get(job.avatar), seq))
    return FileResponse(path, media_type="model/gltf-binary", filename=f"{job_id}_{seq}.glb", headers=_source(job, source))


@router.get("/{job_id}/gaussians/{seq}.ply",
            summary="Frame seq's 3D Gaussians (3DGS PLY; submit with outputs=gaussians for the predicted ones)",
            response_class=FileResponse, responses={**DONE, 200: {"content": {"application/octet-stream": {}}}})
async def get_gaussians(job_id: str, seq: int, gw: GatewayDep, tenant: TenantDep) -> FileResponse:
    job, d = await run_in_threadpool(_done_job, gw, tenant, job_id)
    path, source = await run_in_threadpool(lambda: gaussians_ply(d, gw.characters.get(job.avatar), seq))
    return FileResponse(path, media_type="application/octet-stream", filename=f"{job_id}_{seq}.ply",
                        headers=_source(job, source))
