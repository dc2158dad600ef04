"""GET /v1/avatars: the avatar bundles this deployment serves."""

from __future__ import annotations

import json

from fastapi import APIRouter
from pydantic import BaseModel

from egoavatar.paths import avatars_dir
from services.gateway.api.deps import AUTH_RESPONSES, GatewayDep, TenantDep

router = APIRouter(prefix="/avatars", tags=["avatars"])


class Avatar(BaseModel):
    name: str
    subject: str
    components: list[str]


@router.get("", summary="List avatars", responses=AUTH_RESPONSES)
def list_avatars(gw: GatewayDep, _tenant: TenantDep) -> list[Avatar]:
    out = []
    for name in gw.avatars():
        manifest = json.loads((avatars_dir() / name / "manifest.json").read_text())
        out.append(Avatar(name=name, subject=manifest.get("subject", name), components=sorted(manifest.get("components", {}))))
    return out
