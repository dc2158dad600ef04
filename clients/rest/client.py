"""A small httpx client of the gateway's /v1 REST API."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import httpx

_MEDIA = {".mp4": "video/mp4", ".mov": "video/quicktime", ".mkv": "video/x-matroska"}


class ApiError(Exception):
    def __init__(self, status: int, detail: str):
        super().__init__(f"HTTP {status}: {detail}")
        self.status, self.detail = status, detail


class _Progress:
    """A read-only file wrapper that reports bytes read (httpx streams multipart files by read())."""

    def __init__(self, fh: IO[bytes], callback: Callable[[int], None]):
        self.fh, self.callback = fh, callback

    def read(self, n: int = -1) -> bytes:
        data = self.fh.read(n)
        self.callback(len(data))
        return data

    def __getattr__(self, name: str):
        return getattr(self.fh, name)


class EgoAvatarClient:
    def __init__(self, url: str = "http://127.0.0.1:8000", token: str = "", client: httpx.Client | None = None,
                 timeout_s: float = 120.0):
        self.http = client or httpx.Client(base_url=url.rstrip("/"), timeout=timeout_s)
        self.http.headers["Authorization"] = f"Bearer {token}"

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> EgoAvatarClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method: str, path: str, **kw) -> httpx.Response:
        resp = self.http.request(method, path, **kw)
        if resp.status_code >= 400:
            try:
                detail = resp.json().get("detail", resp.text)
            except ValueError:
                detail = resp.text
            raise ApiError(resp.status_code, str(detail))
        return resp

    def avatars(self) -> list[dict[str, Any]]:
        return self._call("GET", "/v1/avatars").json()

    def upload(self, video: Path, head_pose: Path | None = None, avatar: str = "s1", views: str = "front",
               preset: str = "realtime", progress: Callable[[int], None] | None = None, outputs: str = "") -> str:
        """POST /v1/jobs (the file is streamed, not read into memory); -> the job id. ``outputs="gaussians"``
        keeps every frame's predicted Gaussians for /gaussians/{seq}.ply (else they are made from the mesh)."""
        video = Path(video)
        with contextlib.ExitStack() as stack:
            fv = stack.enter_context(video.open("rb"))
            fh: Any = _Progress(fv, progress) if progress else fv
            files: dict[str, Any] = {"video": (video.name, fh, _MEDIA.get(video.suffix.lower(), "video/mp4"))}
            if head_pose:
                hp = stack.enter_context(Path(head_pose).open("rb"))
                files["head_pose"] = (Path(head_pose).name, hp, "application/json" if Path(head_pose).suffix == ".json"
                                      else "text/csv")
            data = {"avatar": avatar, "views": views, "preset": preset, **({"outputs": outputs} if outputs else {})}
            resp = self._call("POST", "/v1/jobs", files=files, data=data)
        return resp.json()["id"]

    def job(self, job_id: str) -> dict[str, Any]:
        return self._call("GET", f"/v1/jobs/{job_id}").json()

    def jobs(self) -> list[dict[str, Any]]:
        return self._call("GET", "/v1/jobs").json()

    def wait(self, job_id: str, timeout_s: float = 600.0, poll_s: float = 0.5,
             on_progress: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        """Poll until the job is done or failed (raises ApiError 504-like on timeout)."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if on_progress:
                on_progress(job)
            if job["state"] in ("done", "failed"):
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['state']} after {timeout_s:.0f} s")
            time.sleep(poll_s)

    def download(self, job_id: str, path: str, out: Path) -> Path:
        """GET /v1/jobs/{id}/{path} (video, motion.bvh, frames/3, mesh/3.glb, gaussians/3.ply) streamed to ``out``."""
        return self.download_file(job_id, path, out)[0]

    def download_file(self, job_id: str, path: str, out: Path) -> tuple[Path, dict[str, str]]:
        """As download; also -> where the file came from: the ``X-Egoavatar-*`` response headers without the
        prefix (``motion``: pipeline | partial | rest-pose; ``source``: pipeline | posed-template | from-mesh ...)."""
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        with self.http.stream("GET", f"/v1/jobs/{job_id}/{path}") as resp:
            if resp.status_code >= 400:
                resp.read()
                try:
                    detail = resp.json().get("detail", resp.text)
                except ValueError:
                    detail = resp.text
                raise ApiError(resp.status_code, str(detail))
            with out.open("wb") as fh:
                for chunk in resp.iter_bytes():
                    fh.write(chunk)
            prefix = "x-egoavatar-"
            provenance = {k[len(prefix):]: v for k, v in resp.headers.items() if k.lower().startswith(prefix)}
        return out, provenance

    def delete(self, job_id: str) -> None:
        self._call("DELETE", f"/v1/jobs/{job_id}")
