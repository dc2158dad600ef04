"""The gateway in-process (real HTTP and gRPC ports, pass-through stage workers as threads): REST jobs,
validation of uploads, auth, tenant isolation, rate limits, the Headset stream and the live viewer."""

from __future__ import annotations

import json
import threading
import time
from fractions import Fraction
from pathlib import Path

import av
import cv2
import grpc
import httpx
import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient
from gateway_harness import local_gateway
from pydantic import ValidationError
from redis_server import redis_server
from starlette.websockets import WebSocketDisconnect

from clients.headset import stream
from egoavatar.errors import ArtifactError, InvalidInputError, NotFoundError
from egoavatar.v1 import egoavatar_pb2 as pb
from egoavatar.v1 import egoavatar_pb2_grpc as pbg
from egoavatar.video import Mp4Writer
from services.gateway.core.config import Settings
from services.gateway.core.errors import (
    PayloadTooLargeError,
    RateLimitedError,
    UnauthenticatedError,
    UnsupportedMediaError,
    status_of,
)
from services.gateway.main import create_app
from services.gateway.views import parse_views

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "s1_test_hmd"
A, B = "tokA-test-0001", "tokB-test-0002"


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def media(tmp_path_factory) -> dict[str, Path]:
    """Short clips and broken files made from the committed sample."""
    d = tmp_path_factory.mktemp("media")
    frames = []
    with av.open(str(SAMPLE / "ego.mp4")) as c:
        for f in c.decode(video=0):
            frames.append(f.to_ndarray(format="rgb24"))
            if len(frames) == 20:
                break
    w = Mp4Writer(d / "clip.mp4", Fraction(25), 320, 256)
    for f in frames:
        w.write(f)
    w.close()
    rows = (SAMPLE / "head_pose.csv").read_text().splitlines()
    (d / "clip.csv").write_text("\n".join(rows[:21]) + "\n")
    bad = rows[:21]
    bad[5] = bad[5].rsplit(",", 1)[0] + ",nan"
    (d / "nan.csv").write_text("\n".join(bad) + "\n")
    (d / "nan.json").write_text(json.dumps([{"t": [0, 1.6, 0], "q": [1, 0, 0, 0]}] * 19 + [{"t": [0, float("nan"), 0],
                                                                                             "q": [1, 0, 0, 0]}]))
    (d / "short.csv").write_text("\n".join(rows[:6]) + "\n")
    data = (SAMPLE / "ego.mp4").read_bytes()
    (d / "truncated.mp4").write_bytes(data[: len(data) // 2])  # moov at the end: no index
    faststart = (d / "clip.mp4").read_bytes()  # moov first: frames missing
    (d / "truncated_faststart.mp4").write_bytes(faststart[: int(len(faststart) * 0.5)])
    (d / "notvideo.mp4").write_bytes(b"this is not a video\n" * 100)
    w = Mp4Writer(d / "8k.mp4", Fraction(25), 7680, 4320)
    w.write(np.zeros((4320, 7680, 3), np.uint8))
    w.close()
    (d / "big.mp4").write_bytes(b"\0" * (4 * 2**20))
    return {p.name.replace(".", "_").removesuffix("_mp4"): p for p in d.iterdir()}


@pytest.fixture(scope="module")
def gw(tmp_path_factory):
    # the module's tests send many wrong tokens on purpose: the per-address failure limit has its own test
    with local_gateway(tmp_path_factory.mktemp("jobs"), max_upload_mb=3, live_max_inflight=3, auth_fail_burst=10_000) as g:
        yield g


@pytest.fixture(scope="module")
def http(gw):
    with httpx.Client(base_url=gw.url, timeout=60) as c:
        yield c


def upload(http: httpx.Client, video: Path, token: str = A, head_pose: Path | None = None, **fields) -> httpx.Response:
    files = {"video": (video.name, video.read_bytes(), "video/mp4")}
    if head_pose is not None:
        files["head_pose"] = (head_pose.name, head_pose.read_bytes(), "text/csv")
    return http.post("/v1/jobs", headers=auth(token), files=files, data=fields)


def wait_job(http: httpx.Client, job_id: str, token: str = A, timeout_s: float = 60) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = http.get(f"/v1/jobs/{job_id}", headers=auth(token)).json()
        if job["state"] in ("done", "failed"):
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not finish: {job}")


# ---------------------------------------------------------------------------------------------- units
def test_settings_refuse_unsafe_defaults(monkeypatch):
    for k in ("EGOAVATAR_TOKENS", "EGOAVATAR_REDIS_URL", "EGOAVATAR_ENVIRONMENT"):
        monkeypatch.delenv(k, raising=False)
    with pytest.raises(ValidationError, match="EGOAVATAR_TOKENS is empty"):
        Settings()
    with pytest.raises(ValidationError, match="placeholder or shorter"):
        Settings(tokens="a:changethis", redis_url="redis://:s3cret-s3cret@redis:6379/0")
    with pytest.raises(ValidationError, match="no password or a placeholder"):
        Settings(tokens="a:" + "x" * 24, redis_url="redis://:change-me@redis:6379/0")
    with pytest.raises(ValidationError, match="share a token"):
        Settings(environment="development", tokens="a:tok-0001,b:tok-0001")
    with pytest.raises(ValidationError, match="tenant:token"):
        Settings(environment="development", tokens="no-colon-here")
    ok = Settings(tokens="a:" + "x" * 24 + ",b:" + "y" * 24, redis_url="redis://:s3cret-s3cret@redis:6379/0")
    assert ok.token_tenants == {"x" * 24: "a", "y" * 24: "b"}
    monkeypatch.setenv("EGOAVATAR_ENVIRONMENT", "development")
    assert Settings().token_tenants == {"changethis": "dev"}  # development only
    # fewer frames in flight than the ik stage reads ahead of an upload's frame would stall every job
    with pytest.raises(ValidationError, match="job_inflight"):
        Settings(job_inflight=8)


def test_domain_errors_map_once_to_http_and_grpc():
    cases = {UnauthenticatedError("x"): (401, grpc.StatusCode.UNAUTHENTICATED),
             RateLimitedError("x", 1.0): (429, grpc.StatusCode.RESOURCE_EXHAUSTED),
             PayloadTooLargeError("x"): (413, grpc.StatusCode.RESOURCE_EXHAUSTED),
             UnsupportedMediaError("x"): (415, grpc.StatusCode.INVALID_ARGUMENT),
             NotFoundError("x"): (404, grpc.StatusCode.NOT_FOUND),
             InvalidInputError("x"): (422, grpc.StatusCode.INVALID_ARGUMENT),
             ArtifactError("x"): (500, grpc.StatusCode.INTERNAL),
             RuntimeError("x"): (500, grpc.StatusCode.INTERNAL)}
    for exc, (code, rpc) in cases.items():
        assert status_of(exc)[:2] == (code, rpc), exc


def test_view_specs():
    spec = parse_views("front, ego,front", 6, 10**6)
    assert spec.names() == ["front", "ego"]
    cam = {"name": "top", "width": 64, "height": 48, "world_to_camera": np.eye(4).ravel().tolist()}
    spec = parse_views(json.dumps(["orbit", cam]), 6, 10**6)
    assert spec.names() == ["orbit", "top"] and np.asarray(spec.cameras[0]["K"]).shape == (3, 3)
    rows = {**cam, "world_to_camera": np.eye(4).tolist(), "K": spec.cameras[0]["K"]}  # matrices as rows
    assert parse_views(json.dumps([rows]), 6, 10**6).cameras == spec.cameras
    views = spec.cameras_for(3, np.array([0.0, 0.9, 0.0]), np.eye(4), (320, 256))
    assert [v.name for v in views] == ["orbit", "top"] and len(views[1].world_to_camera) == 16
    for bad, msg in [("sideways", "unknown named view"), ("[1]", "view name or a camera"), ("[{", "not valid JSON"),
                     (json.dumps([{**cam, "width": 4}]), "8..4096"), (json.dumps([{**cam, "name": "a b"}]), "name"),
                     (json.dumps([{**cam, "world_to_camera": (2 * np.eye(4)).ravel().tolist()}]), "rigid"),
                     (json.dumps([{**cam, "name": "viewer"}]), "reserved"),
                     # issue #26: each of these was a 500 or a late failure in the render stage
                     (json.dumps([{"name": "a", "width": 64, "height": 64, "fov_deg": 0}]), "greater than 0"),
                     ('[{"name": "a", "width": 1e400, "height": 64}]', "8..4096"),
                     (json.dumps([{"name": "a", "width": 64, "height": 64, "K": [0.0] * 9}]), "positive focal"),
                     (json.dumps([{"name": "a", "width": 64, "height": 64, "fov_deg": -60}]), "greater than 0"),
                     (json.dumps([{"name": "a", "width": 64, "height": 64, "fov_deg": 180}]), "less than 180"),
                     (json.dumps([{**cam, "world_to_camera": [1e400] * 16}]).replace("Infinity", "1e400"), "finite"),
                     (json.dumps([{**cam, "lens": "tilt-shift"}]), "Extra inputs")]:
        with pytest.raises(InvalidInputError, match=msg):
            parse_views(bad, 6, 10**6)
    with pytest.raises(InvalidInputError, match="limit is 2"):
        parse_views("front,orbit,ego", 2, 10**6)


# ---------------------------------------------------------------------------------------------- REST
def test_probes_metrics_and_docs_need_no_token(http):
    assert http.get("/healthz").json() == {"status": "ok"}
    ready = http.get("/readyz")
    assert ready.status_code == 200 and ready.json()["checks"]["redis"] == "ok"
    assert "egoavatar_gateway_requests_total" in http.get("/metrics").text
    assert http.get("/").status_code == 200 and "upload-form" in http.get("/").text
    body = http.get("/openapi.json").json()["paths"]["/v1/jobs"]["post"]["requestBody"]
    schema = body["content"]["multipart/form-data"]["schema"]
    assert schema["properties"]["video"]["format"] == "binary" and "head_pose" in schema["properties"]


def test_every_v1_route_needs_a_valid_token(http):
    paths = http.get("/openapi.json").json()["paths"]
    checked = 0
    for path, methods in paths.items():
        if not path.startswith("/v1"):
            continue
        url = path.replace("{job_id}", "0" * 32).replace("{session_id}", "0" * 32).replace("{seq}", "0")
        for method in methods:
            for headers in ({}, auth("wrong-token"), {"Authorization": f"Basic {A}"}):
                r = http.request(method.upper(), url, headers=headers)
                assert r.status_code == 401, (method, url, r.status_code)
                assert r.headers["www-authenticate"] == "Bearer"
            checked += 1
    assert checked >= 12


def test_job_lifecycle_and_results(gw, http, media):
    r = upload(http, media["clip"], head_pose=media["clip_csv"], views="front,ego")
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    assert r.headers["location"] == f"/v1/jobs/{job_id}"
    job = wait_job(http, job_id)
    assert job["state"] == "done", job
    assert (job["frames_done"], job["frames_total"], job["head_pose"], job["views"]) == (20, 20, "track", ["front", "ego"])
    assert job["video"]["codec"] == "h264" and job["fps"] == 25.0 and job["motion"] == "pipeline"
    stages = job["timings"]["stages"]
    assert {"gateway", "pose", "ik", "geometry", "render"} <= set(stages) and stages["render"]["frames"] == 20
    assert job["timings"]["end_to_end"]["p95_ms"] > 0
    h = auth(A)
    video = http.get(f"/v1/jobs/{job_id}/video", headers=h)
    assert video.status_code == 200 and video.headers["content-type"] == "video/mp4"
    out = Path(media["clip"].parent / f"{job_id}.mp4")
    out.write_bytes(video.content)
    with av.open(str(out)) as c:
        s = c.streams.video[0]
        assert (s.width, s.height) == (256 + 320, 256)  # views side by side
        assert sum(1 for _ in c.decode(s)) == 20
    ego = http.get(f"/v1/jobs/{job_id}/frames/7", params={"view": "ego"}, headers=h)
    img = cv2.imdecode(np.frombuffer(ego.content, np.uint8), cv2.IMREAD_COLOR)
    assert ego.headers["content-type"] == "image/jpeg" and img.shape == (256, 320, 3)
    assert http.get(f"/v1/jobs/{job_id}/frames/20", headers=h).status_code == 404
    assert http.get(f"/v1/jobs/{job_id}/frames/0", params={"view": "side"}, headers=h).status_code == 404
    bvh = http.get(f"/v1/jobs/{job_id}/motion.bvh", headers=h)
    from egoavatar.bvh import parse_bvh

    assert bvh.headers["x-egoavatar-motion"] == "pipeline" and parse_bvh(bvh.text).num_frames == 20
    glb = http.get(f"/v1/jobs/{job_id}/mesh/3.glb", headers=h)
    assert glb.content[:4] == b"glTF" and glb.headers["x-egoavatar-source"] == "posed-template"
    ply = http.get(f"/v1/jobs/{job_id}/gaussians/3.ply", headers=h)
    (out.parent / "g.ply").write_bytes(ply.content)
    from egoavatar.splatting import load_ply

    assert load_ply(out.parent / "g.ply").means.shape[0] > 1000
    assert http.get(f"/v1/jobs/{job_id}/mesh/99.glb", headers=h).status_code == 404
    assert job_id in [j["id"] for j in http.get("/v1/jobs", headers=h).json()]
    assert http.delete(f"/v1/jobs/{job_id}", headers=h).status_code == 204
    assert http.get(f"/v1/jobs/{job_id}", headers=h).status_code == 404
    deadline = time.monotonic() + 5
    while (gw.gateway.settings.data_dir / job_id).exists():  # files go with the job
        assert time.monotonic() < deadline
        time.sleep(0.05)


def test_static_head_pose_without_a_track(http, media):
    r = upload(http, media["clip"], views="orbit")
    job = wait_job(http, r.json()["id"])
    assert job["state"] == "done" and job["head_pose"] == "static"


def test_a_tenant_sees_only_its_own_jobs(http, media):
    job_id = upload(http, media["clip"], token=A).json()["id"]
    for path in ("", "/video", "/frames/0", "/motion.bvh", "/mesh/0.glb", "/gaussians/0.ply"):
        r = http.get(f"/v1/jobs/{job_id}{path}", headers=auth(B))
        assert r.status_code == 404 and "not found" in r.json()["detail"], path
    assert http.delete(f"/v1/jobs/{job_id}", headers=auth(B)).status_code == 404
    assert job_id not in [j["id"] for j in http.get("/v1/jobs", headers=auth(B)).json()]
    assert wait_job(http, job_id, A)["state"] == "done"


@pytest.mark.parametrize(("case", "status", "message"), [
    ("big", 413, "over the limit"),
    ("notvideo", 415, "not a video file"),
    ("truncated", 422, "truncated or corrupt"),
    ("truncated_faststart", 422, "truncated"),
    ("8k", 422, "resolution 7680x4320 is over the limit"),
    ("nan_csv", 422, "finite"),
    ("nan_json", 422, "NaN"),
    ("short_pose", 422, "has 5 poses; the video has 20 frames"),
    ("avatar", 422, "unknown avatar 'nobody'"),
    ("views", 422, "unknown named view"),
    ("preset", 422, "preset must be realtime or quality"),
    ("field", 422, "unknown form field"),
])
def test_bad_uploads_get_a_clear_4xx(http, media, case, status, message):
    clip, kw, pose = media["clip"], {}, None
    if case in ("big", "notvideo", "truncated", "truncated_faststart", "8k"):
        clip = media[case]
    elif case in ("nan_csv", "nan_json"):
        pose = media[case]
    elif case == "short_pose":
        pose = media["short_csv"]
    else:
        kw = {"avatar": {"avatar": "nobody"}, "views": {"views": "sideways"}, "preset": {"preset": "fastest"},
              "field": {"colour": "red"}}[case]
    r = upload(http, clip, head_pose=pose, **kw)
    assert r.status_code == status, r.text
    assert message in r.json()["detail"]


def test_the_gateway_keeps_serving_after_bad_input(gw, http, media):
    """Every rejected upload leaves nothing behind, and a good job right after it runs to the end."""
    before = set(gw.gateway.settings.data_dir.iterdir())
    for case in ("big", "notvideo", "truncated", "8k"):
        assert upload(http, media[case]).status_code in (413, 415, 422), case
    assert upload(http, media["clip"], head_pose=media["nan_csv"]).status_code == 422
    assert not set(gw.gateway.settings.data_dir.iterdir()) - before  # no half-written job folders
    assert http.get("/readyz").status_code == 200
    r = upload(http, media["clip"], head_pose=media["clip_csv"])
    assert r.status_code == 202 and wait_job(http, r.json()["id"])["state"] == "done"
    stats = stream(gw.grpc_target, A, media["clip"], max_frames=5, realtime=False, lossless=True)
    assert stats.delivered == 5, stats.summary()


def test_upload_limits_while_streaming(http, media):
    def chunks():  # no Content-Length: the limit is enforced as the body arrives
        yield b"--xyz\r\nContent-Disposition: form-data; name=\"video\"; filename=\"a.mp4\"\r\n\r\n"
        for _ in range(8):
            yield b"\0" * 2**19
    r = http.post("/v1/jobs", headers={**auth(A), "Content-Type": "multipart/form-data; boundary=xyz"}, content=chunks())
    assert r.status_code == 413
    r = http.post("/v1/jobs", headers=auth(A), content=b"x" * 10)
    assert r.status_code == 415
    r = http.post("/v1/jobs", headers=auth(A), files={"head_pose": ("h.csv", b"frame\n")})
    assert r.status_code == 422 and "missing file field 'video'" in r.json()["detail"]


def test_rate_limit_per_token(gw):
    s = gw.gateway.settings.model_copy(update={"rate_per_s": 0.01, "rate_burst": 3})
    with TestClient(create_app(settings=s)) as c:
        codes = [c.get("/v1/avatars", headers=auth(A)).status_code for _ in range(4)]
        assert codes == [200, 200, 200, 429]
        r = c.get("/v1/avatars", headers=auth(A))
        assert int(r.headers["retry-after"]) >= 1 and "rate limit" in r.json()["detail"]
        assert f"retry in {r.headers['retry-after']} s" in r.json()["detail"]  # the body and the header agree
        assert "tenantA" not in c.get("/metrics").text  # tenant names are not in the public metrics' labels
        assert c.get("/v1/avatars", headers=auth(B)).status_code == 200  # per token
        assert [a["name"] for a in c.get("/v1/avatars", headers=auth(B)).json()] == ["s1", "s2", "s3"]


def test_failed_authentication_is_rate_limited_per_address(gw):
    """200 wrong tokens from one address: 429 with Retry-After after at most 20; then even a valid token waits."""
    from services.gateway.core.metrics import AUTH_FAILURES

    invalid, blocked = AUTH_FAILURES.labels("invalid"), AUTH_FAILURES.labels("blocked")
    before = invalid._value.get(), blocked._value.get()
    # a refill slow enough that no slow machine earns a 21st try during the 200 requests (0.2/s would in 5 s)
    s = gw.gateway.settings.model_copy(update={"auth_fail_burst": 20, "auth_fail_per_s": 1e-4})
    with TestClient(create_app(settings=s)) as c:
        codes = [c.get("/v1/jobs", headers=auth("wrong-token-0000")).status_code for _ in range(200)]
        assert set(codes[:20]) == {401} and set(codes[20:]) == {429}, codes[:25]
        r = c.get("/v1/jobs", headers=auth(A))
        assert r.status_code == 429 and "failed authentications" in r.json()["detail"]
        assert f"retry in {r.headers['retry-after']} s" in r.json()["detail"]
        assert (invalid._value.get() - before[0], blocked._value.get() - before[1]) == (20, 181)
        assert 'egoavatar_gateway_auth_failures_total{reason="blocked"}' in c.get("/metrics").text


def test_openapi_documents_every_status_and_options_lists_methods(http):
    paths = http.get("/openapi.json").json()["paths"]
    for path, methods in paths.items():
        if path.startswith("/v1"):
            for method, op in methods.items():
                assert {"401", "429", "503"} <= set(op["responses"]), (method, path)
    for path in ("/v1/avatars", "/v1/sessions", "/v1/sessions/{session_id}"):
        assert "401" in paths[path]["get"]["responses"]
    r = http.options("/v1/jobs")
    assert r.status_code == 204 and {"GET", "POST", "OPTIONS"} <= set(r.headers["allow"].split(", "))
    assert set(http.options(f"/v1/jobs/{'0' * 32}").headers["allow"].split(", ")) >= {"GET", "DELETE"}


def test_a_stalled_upload_times_out():
    import asyncio

    from services.gateway.core.errors import RequestTimeoutError
    from services.gateway.media import read_form

    async def stalled():
        yield b"--b\r\nContent-Disposition: form-data; name=\"video\"; filename=\"v.mp4\"\r\n\r\nabc"
        await asyncio.sleep(10)

    async def run(d):
        await read_form("multipart/form-data; boundary=b", None, stalled(), d, {"video"}, 10**6, idle_s=0.2)

    import tempfile

    with tempfile.TemporaryDirectory() as d, pytest.raises(RequestTimeoutError, match="stalled"):
        asyncio.run(run(Path(d)))
    assert status_of(RequestTimeoutError("x"))[0] == 408


def test_rest_answers_503_while_redis_is_away(gw, tmp_path):
    from egoavatar.pipeline.topology import free_port

    s = gw.gateway.settings.model_copy(update={"redis_url": f"redis://127.0.0.1:{free_port()}/0", "data_dir": tmp_path})
    with TestClient(create_app(settings=s)) as c:
        for url in ("/v1/jobs", f"/v1/jobs/{'0' * 32}", "/v1/sessions"):
            r = c.get(url, headers=auth(A))
            assert r.status_code == 503, (url, r.text)
            assert "Redis" in r.json()["detail"] and r.json()["code"] == "unavailable" and r.headers["retry-after"] == "2"
        assert c.get("/readyz").status_code == 503


def test_unfinished_and_stuck_jobs(gw, media, tmp_path):
    """Without stage workers: results are 409 / 404 while running, and the job fails with a clear timeout."""
    with redis_server("pw-for-stuck") as url:
        s = gw.gateway.settings.model_copy(update={"redis_url": url, "job_result_timeout_s": 1.5, "data_dir": tmp_path})
        with TestClient(create_app(settings=s)) as c:
            r = c.post("/v1/jobs", headers=auth(A), files={"video": ("c.mp4", media["clip"].read_bytes(), "video/mp4")})
            job_id = r.json()["id"]
            time.sleep(0.3)
            assert c.get(f"/v1/jobs/{job_id}/video", headers=auth(A)).status_code == 409
            frame = c.get(f"/v1/jobs/{job_id}/frames/0", headers=auth(A))
            assert frame.status_code == 404 and "not rendered yet" in frame.json()["detail"]
            deadline = time.monotonic() + 20
            while (job := c.get(f"/v1/jobs/{job_id}", headers=auth(A)).json())["state"] != "failed":
                assert time.monotonic() < deadline, job
                time.sleep(0.2)
            assert "no result from the pipeline" in job["error"]
            conflict = c.get(f"/v1/jobs/{job_id}/motion.bvh", headers=auth(A))
            assert conflict.status_code == 409 and "failed" in conflict.json()["detail"]


# ---------------------------------------------------------------------------------------------- gRPC Headset
def test_headset_stream_returns_every_frame_with_latency(gw, http):
    from egoavatar.studio.capture import read_head_pose_csv

    poses = read_head_pose_csv(SAMPLE / "head_pose.csv")
    stats = stream(gw.grpc_target, A, SAMPLE / "ego.mp4", poses, max_frames=40, views=("front", "orbit"))
    assert stats.sent == stats.received == 40
    # every frame is answered: rendered, or dropped by a stage it would have reached late (the real stages on
    # two cores render ~10 frames/s, the clip streams at 25)
    assert stats.delivered + stats.dropped == 40 and stats.delivered >= 10, stats.summary()
    assert stats.views["front"] == stats.views["orbit"] == stats.delivered
    assert {"gateway", "pose", "ik", "geometry", "render"} <= set(stats.stage_ms)
    assert stats.percentiles()["p95_ms"] < 1000
    session = http.get(f"/v1/sessions/{stats.session_id}", headers=auth(A)).json()
    assert session["state"] == "closed" and session["frames_in"] == 40 and session["frames_out"] == stats.delivered
    assert http.get(f"/v1/sessions/{stats.session_id}", headers=auth(B)).status_code == 404


def test_headset_backpressure_drops_instead_of_queueing(gw):
    answered: list[int] = []
    stats = stream(gw.grpc_target, A, SAMPLE / "ego.mp4", max_frames=80, realtime=False,
                   on_result=lambda res, _t: answered.append((res.frame if res.WhichOneof("result") == "frame"
                                                              else res.error).header.seq))
    assert stats.sent == stats.received == 80 and sorted(answered) == list(range(80))  # one response per frame
    assert stats.dropped > 0 and stats.delivered > 0, stats.summary()
    assert stats.percentiles()["p99_ms"] < 1000


def test_live_window_halves_when_late_and_grows_back():
    from services.gateway.headset import LiveWindow

    w = LiveWindow(maximum=4, target_s=0.5)
    assert w.limit == 4
    w.on_result(0.8, False, now=10.0)  # late: halve
    assert w.limit == 2
    w.on_result(0.9, False, now=10.2)  # within target_s of the last cut: one cut per round trip
    assert w.limit == 2
    w.on_result(None, True, now=10.6)  # a stage dropped a stale frame
    assert w.limit == 1
    w.on_result(None, True, now=11.2)
    assert w.limit == 1  # never below one
    for _ in range(12):  # timely results: +1 frame per window's worth
        w.on_result(0.1, False, now=12.0)
    assert w.limit == 4 and w.size == 4.0  # up to the maximum, not past it
    w.on_result(None, False, now=13.0)  # other errors (invalid input) say nothing about congestion
    assert w.size == 4.0


def test_live_sessions_share_the_gateways_frames_in_flight_in_turns():
    """Issue #25: N headsets keep at most ``live_inflight_total`` frames in the pipeline, each its equal part,
    taking turns."""
    from services.gateway.headset import LiveShare

    class Session:
        in_flight = 0

    share = LiveShare(total=3, slack=1, active_s=0.25)
    a, b, c, d = Session(), Session(), Session(), Session()
    assert share.per_session == 3  # no session yet: the whole budget
    share.join(a)
    assert share.admits(a, window=2, now=0.0) and share.per_session == 3
    a.in_flight = 2
    assert not share.admits(a, window=2, now=0.01)  # its own window
    share.join(b)
    assert share.per_session == 2 and share.in_flight() == 2
    assert not share.admits(a, window=4, now=0.02)  # its part of the budget, ceil(3 / 2)
    assert share.admits(b, window=2, now=0.03)  # a newcomer starts level with the others (1 admitted)
    b.in_flight = 1
    assert not share.admits(b, window=2, now=0.04)  # the gateway's budget is spent (2 + 1)
    a.in_flight = b.in_flight = 0
    # turns: a has had 1 frame, b 2; b may lead by one more (slack), then waits for a
    assert share.admits(b, window=2, now=0.05)  # b: 3
    b.in_flight = 0
    assert not share.admits(b, window=2, now=0.06)  # 3 > 1 + 1
    assert share.admits(a, window=2, now=0.07)  # a: 2
    a.in_flight = 0
    assert share.admits(b, window=2, now=0.08)  # 3 <= 2 + 1: b again
    b.in_flight = 0
    # a session that stops offering frames does not hold the others back, and comes back level
    assert share.admits(b, window=2, now=0.50) and share.admits(b, window=2, now=0.51)  # a idle since 0.07
    a.in_flight = b.in_flight = 0
    assert share.admits(a, window=2, now=0.52)  # back: levelled up to b's 5, then 6
    for s in (c, d):
        share.join(s)
    a.in_flight = 1
    assert share.per_session == 1
    share.leave(b)
    assert share.per_session == 1  # three sessions, ceil(3 / 3)
    share.leave(a)
    assert not share.admits(a, window=2, now=0.6)  # a closed session's late frame: refused, not re-added
    assert share.per_session == 2 and share.in_flight() == 0
    share.leave(a)  # leaving twice is harmless


def _raw_stream(target: str, requests: list[pb.HeadsetRequest], token: str | None = A):
    with grpc.insecure_channel(target) as ch:
        md = (("authorization", f"Bearer {token}"),) if token else ()
        return list(pbg.HeadsetStub(ch).Stream(iter(requests), metadata=md, timeout=30))


def test_headset_refuses_bad_calls(gw):
    cfg = pb.HeadsetRequest(config=pb.SessionConfig(avatar="s1", named_views=["front"]))
    for token in (None, "wrong-token"):
        with pytest.raises(grpc.RpcError) as e:
            _raw_stream(gw.grpc_target, [cfg], token)
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    bad = [([pb.HeadsetRequest(frame=pb.EgoFrame())], "first message"),
           ([pb.HeadsetRequest(config=pb.SessionConfig(avatar="nobody"))], "unknown avatar"),
           ([pb.HeadsetRequest(config=pb.SessionConfig(named_views=["sideways"]))], "unknown named view")]
    for reqs, msg in bad:
        with pytest.raises(grpc.RpcError) as e:
            _raw_stream(gw.grpc_target, reqs)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and msg in e.value.details()
    # a bad frame is answered (invalid_input) and the session goes on
    img = cv2.imencode(".jpg", np.zeros((256, 320, 3), np.uint8))[1].tobytes()
    good = pb.EgoFrame(image=img, encoding="jpeg", header=pb.FrameHeader(image_width=320, image_height=256))
    good.header.seq, good.header.capture_time = 1, time.time()
    nan = pb.EgoFrame(image=img, encoding="jpeg",
                      header=pb.FrameHeader(image_width=320, image_height=256, camera_to_world=[float("nan")] * 16))
    out = _raw_stream(gw.grpc_target, [cfg, pb.HeadsetRequest(frame=nan), pb.HeadsetRequest(frame=good)])
    assert out[0].WhichOneof("msg") == "session_id"
    results = {r.result.WhichOneof("result"): r.result for r in out[1:]}
    assert results["error"].error.code == "invalid_input" and "finite" in results["error"].error.message
    assert results["frame"].frame.header.seq == 1 and len(results["frame"].frame.views) == 1


def test_live_viewer_websocket_with_mouse_orbit(gw, http):
    done: dict = {}
    t = threading.Thread(target=lambda: done.update(stats=stream(gw.grpc_target, A, SAMPLE / "ego.mp4", max_frames=150)))
    t.start()
    deadline = time.monotonic() + 20
    while not (sessions := http.get("/v1/sessions", headers=auth(A)).json()):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    sid = sessions[0]["id"]
    assert http.get("/v1/sessions", headers=auth(B)).json() == []
    with TestClient(create_app(gw.gateway)) as c:
        for protocols in (["egoavatar.v1"], ["egoavatar.v1", f"bearer.{B}"]):  # no token; another tenant's
            with pytest.raises(WebSocketDisconnect), c.websocket_connect(f"/v1/sessions/{sid}/live",
                                                                          subprotocols=protocols) as ws:
                ws.receive_bytes()
        with c.websocket_connect(f"/v1/sessions/{sid}/live", subprotocols=["egoavatar.v1", f"bearer.{A}"]) as ws:
            jpg = ws.receive_bytes()
            assert cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR) is not None
            assert json.loads(ws.receive_text())["view"] == "front"
            ws.send_text(json.dumps({"azimuth": 1.0, "elevation": 0.3, "distance": 2.5}))
            for _ in range(40):
                ws.receive_bytes()
                meta = json.loads(ws.receive_text())
                if meta["view"] == "viewer":
                    break
            assert meta["view"] == "viewer"
            ws.send_text("not json")
            replies = [ws.receive() for _ in range(12)]
            assert any("send {azimuth" in (m.get("text") or "") for m in replies)
    r = redis.Redis.from_url(gw.redis_url)
    assert r.get(f"ea:gw:viewer:{sid}") is not None
    t.join(30)
    assert done["stats"].views["viewer"] > 0 and done["stats"].received == 150
