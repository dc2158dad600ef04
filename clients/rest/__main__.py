"""`python -m clients.rest` (console script egoavatar-rest): upload, poll, download.

  egoavatar-rest --url http://127.0.0.1:8000 --token TOKEN run ego.mp4 --head-pose head_pose.csv --out results/
      [--views front,orbit] [--frame 0 --outputs gaussians]
  egoavatar-rest status JOB | download JOB --out results/ | delete JOB | avatars
The token may also come from EGOAVATAR_TOKEN.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import httpx
from tqdm import tqdm

from clients.rest.client import ApiError, EgoAvatarClient


def _download_all(client: EgoAvatarClient, job_id: str, out: Path, seqs: list[int]) -> list[tuple[Path, dict[str, str]]]:
    """The MP4, the BVH and each asked frame's GLB and PLY; -> [(file, provenance headers)]."""
    wanted = [("video", "video.mp4"), ("motion.bvh", "motion.bvh")]
    for seq in seqs:
        wanted += [(f"mesh/{seq}.glb", f"mesh_{seq:06d}.glb"), (f"gaussians/{seq}.ply", f"gaussians_{seq:06d}.ply")]
    return [client.download_file(job_id, path, out / name) for path, name in wanted]


def _report(files: list[tuple[Path, dict[str, str]]]) -> None:
    for f, provenance in files:
        source = provenance.get("source")
        print(f"wrote {f}" + (f" ({source})" if source else ""))


def _run(client: EgoAvatarClient, a: argparse.Namespace) -> int:
    size = Path(a.video).stat().st_size
    with tqdm(total=size, unit="B", unit_scale=True, desc="upload", file=sys.stderr, disable=a.quiet) as bar:
        job_id = client.upload(a.video, a.head_pose, a.avatar, a.views, a.preset, progress=bar.update,
                               outputs=a.outputs)
    print(f"job: {job_id}", flush=True)
    if a.no_wait:
        return 0
    with tqdm(total=None, unit="frame", desc="render", file=sys.stderr, disable=a.quiet) as bar:
        def progress(job: dict) -> None:
            bar.total = job["frames_total"] or None
            bar.n = job["frames_done"]
            bar.set_postfix_str(job["state"])
            bar.refresh()

        job = client.wait(job_id, timeout_s=a.timeout, on_progress=progress)
    if job["state"] != "done":
        print(f"job {job_id} failed: {job['error']}", file=sys.stderr)
        return 1
    out = Path(a.out)
    files = _download_all(client, job_id, out, a.frame)
    job["downloads"] = {f.name: provenance for f, provenance in files}
    (out / "job.json").write_text(json.dumps(job, indent=1))
    e2e = job.get("timings", {}).get("end_to_end", {})
    print(f"done: {job['frames_done']} frames, pipeline latency mean {e2e.get('mean_ms', float('nan')):.1f} ms; "
          f"motion: {job.get('motion')}")
    _report(files)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="egoavatar-rest", description="egoavatar REST client")
    ap.add_argument("--url", default=os.environ.get("EGOAVATAR_URL", "http://127.0.0.1:8000"))
    ap.add_argument("--token", default=os.environ.get("EGOAVATAR_TOKEN", ""))
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    sub = ap.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="upload a video, wait for the job, download the results")
    run.add_argument("video", type=Path)
    run.add_argument("--head-pose", type=Path, default=None, help="head_pose.csv or JSON")
    run.add_argument("--avatar", default="s1")
    run.add_argument("--views", default="front", help="front, orbit, ego (comma-separated) or a JSON camera list")
    run.add_argument("--preset", default="realtime", choices=["realtime", "quality"])
    run.add_argument("--out", type=Path, default=Path("egoavatar-results"))
    run.add_argument("--frame", type=int, action="append", default=[], help="also download this frame's GLB and PLY")
    run.add_argument("--outputs", default="", choices=["", "gaussians"],
                     help="gaussians: keep every frame's predicted 3D Gaussians (else the PLY is made from the mesh)")
    run.add_argument("--timeout", type=float, default=1800.0)
    run.add_argument("--no-wait", action="store_true", help="print the job id and exit")
    st = sub.add_parser("status", help="print a job's state")
    st.add_argument("job")
    dl = sub.add_parser("download", help="download a finished job's results")
    dl.add_argument("job")
    dl.add_argument("--out", type=Path, default=Path("egoavatar-results"))
    dl.add_argument("--frame", type=int, action="append", default=[])
    de = sub.add_parser("delete", help="cancel and delete a job")
    de.add_argument("job")
    sub.add_parser("avatars", help="list avatars")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if not a.token:
        print("error: no token (--token or EGOAVATAR_TOKEN)", file=sys.stderr)
        return 2
    try:
        with EgoAvatarClient(a.url, a.token) as client:
            if a.cmd == "run":
                return _run(client, a)
            if a.cmd == "status":
                print(json.dumps(client.job(a.job), indent=1))
            elif a.cmd == "download":
                _report(_download_all(client, a.job, a.out, a.frame))
            elif a.cmd == "delete":
                client.delete(a.job)
                print(f"deleted {a.job}")
            elif a.cmd == "avatars":
                print(json.dumps(client.avatars(), indent=1))
    except ApiError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except (OSError, httpx.HTTPError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
