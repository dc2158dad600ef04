"""/v1/sessions: live headset sessions (opened over gRPC Headset.Stream) and their WebSocket viewer.

WebSocket ``/v1/sessions/{id}/live``: authenticate with ``Authorization: Bearer`` or, from a browser,
the subprotocols ``["egoavatar.v1", "bearer.<token>"]``. The server sends each rendered frame as a
binary JPEG message (the ``viewer`` view when a viewer orbit is set, else the first view) and a JSON
text message ``{"seq", "latency_ms", "state"}`` after it; the client may send
``{"azimuth", "elevation", "distance"}`` (radians, metres) to move the session's viewer camera.
Job ids work too (a running job's frames, no orbit).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time

import redis.asyncio as aioredis
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel

from egoavatar.errors import EgoAvatarError, NotFoundError
from egoavatar.v1 import egoavatar_pb2 as pb
from services.gateway.api.deps import AUTH_RESPONSES, GatewayDep, TenantDep, WsGatewayDep, responses, ws_token
from services.gateway.views import Orbit

router = APIRouter(prefix="/sessions", tags=["sessions"])


class Session(BaseModel):
    id: str
    state: str  # live | closed
    avatar: str
    views: list[str]
    flow: str
    started: float
    frames_in: int
    frames_out: int
    dropped: int
    latency_p50_ms: float


def _session(d: dict[str, str]) -> Session:
    return Session(id=d["id"], state=d.get("state", "live"), avatar=d.get("avatar", ""),
                   views=[v for v in d.get("views", "").split(",") if v], flow=d.get("flow", "LIVE"),
                   started=float(d.get("started", 0)), frames_in=int(d.get("frames_in", 0)),
                   frames_out=int(d.get("frames_out", 0)), dropped=int(d.get("dropped", 0)),
                   latency_p50_ms=float(d.get("latency_p50_ms", 0)))


@router.get("", summary="This tenant's live headset sessions", responses=AUTH_RESPONSES)
def list_sessions(gw: GatewayDep, tenant: TenantDep) -> list[Session]:
    return [_session(d) for d in gw.sessions.list(tenant)]


@router.get("/{session_id}", summary="One session's counters", responses=responses(e404="no such session"))
def get_session(session_id: str, gw: GatewayDep, tenant: TenantDep) -> Session:
    return _session(gw.sessions.get(tenant, session_id))


def _pick_view(frame: pb.RenderedFrame) -> pb.RenderedView | None:
    for v in frame.views:
        if v.name == "viewer":
            return v
    return frame.views[0] if frame.views else None


@router.websocket("/{session_id}/live")
async def live(websocket: WebSocket, session_id: str, gw: WsGatewayDep) -> None:
    try:
        tenant = gw.auth.authenticate(ws_token(websocket), websocket.client.host if websocket.client else "")
        try:
            await run_in_threadpool(gw.sessions.get, tenant, session_id)
            is_job = False
        except NotFoundError:
            await run_in_threadpool(gw.store.get, tenant, session_id)
            is_job = True
    except EgoAvatarError:
        await websocket.close(code=1008)  # before accept: the handshake is refused (HTTP 403)
        return
    offered = websocket.scope.get("subprotocols") or []
    await websocket.accept(subprotocol="egoavatar.v1" if "egoavatar.v1" in offered else None)
    r = aioredis.Redis.from_url(gw.settings.redis_url)
    stream = gw.bus.out_stream(session_id)

    async def receive_orbits() -> None:
        while True:
            msg = await websocket.receive_text()
            if is_job:
                continue
            try:
                orbit = Orbit.from_json(json.loads(msg))
            except (EgoAvatarError, json.JSONDecodeError, AttributeError):
                await websocket.send_text(json.dumps({"error": "send {azimuth, elevation, distance} as numbers"}))
                continue
            await run_in_threadpool(gw.sessions.set_viewer, session_id, orbit)

    receiver = asyncio.create_task(receive_orbits())
    last_id, last_check = "$", 0.0
    try:
        while not receiver.done():
            resp = await r.xread({stream: last_id}, count=100, block=250)
            items = resp[0][1] if resp else []
            if items:
                last_id = items[-1][0]
                res = pb.FrameResult()
                for _, fields in reversed(items):  # the newest rendered frame; older ones are stale for a viewer
                    res.ParseFromString(fields[b"p"])
                    if res.WhichOneof("result") == "frame":
                        break
                view = _pick_view(res.frame) if res.WhichOneof("result") == "frame" else None
                if view is not None and view.encoding == "jpeg":
                    h = res.frame.header
                    await websocket.send_bytes(view.image)
                    await websocket.send_text(json.dumps({"seq": h.seq, "view": view.name, "state": "live",
                                                          "latency_ms": round(1000 * (time.time() - h.capture_time), 1)}))
            if time.monotonic() - last_check > 1.0:
                last_check = time.monotonic()
                getter = gw.store.load if is_job else (lambda sid: gw.sessions.get(tenant, sid))
                try:
                    rec = await run_in_threadpool(getter, session_id)
                except NotFoundError:
                    rec = None
                state = (rec.state if is_job else rec.get("state")) if rec is not None else "closed"
                if state not in ("live", "queued", "running"):
                    await websocket.send_text(json.dumps({"state": state}))
                    await websocket.close(code=1000)
                    break
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        receiver.cancel()
        with contextlib.suppress(BaseException):
            await receiver
        await r.aclose()
