"""FastAPI dependencies as Annotated aliases: the gateway state, its settings and the caller's tenant."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, Request, WebSocket
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel

from services.gateway.context import Gateway
from services.gateway.core.auth import bearer
from services.gateway.core.config import Settings
from services.gateway.jobs import JobStore


class ErrorBody(BaseModel):
    """Every error the gateway answers itself: a message that says what to do, and a stable code."""

    detail: str
    code: str


def _error(description: str) -> dict[str, Any]:
    return {"description": description, "model": ErrorBody}


# what every authenticated route can answer besides its own statuses
AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: _error("missing or invalid API token (WWW-Authenticate: Bearer)"),
    429: _error("rate limit exceeded, or too many failed authentications from this address (Retry-After)"),
    503: _error("shutting down, or the job store (Redis) is unavailable (Retry-After)")}


def responses(**statuses: str) -> dict[int | str, dict[str, Any]]:
    """AUTH_RESPONSES plus a route's own error statuses: ``responses(e404="no such job")``."""
    return {**AUTH_RESPONSES, **{int(k[1:]): _error(v) for k, v in statuses.items()}}


_bearer = HTTPBearer(auto_error=False, description="An API token configured by the operator (EGOAVATAR_TOKENS).")


def get_gateway(request: Request) -> Gateway:
    return request.app.state.gateway


def get_ws_gateway(websocket: WebSocket) -> Gateway:
    return websocket.app.state.gateway


GatewayDep = Annotated[Gateway, Depends(get_gateway)]
WsGatewayDep = Annotated[Gateway, Depends(get_ws_gateway)]


def get_settings(gw: GatewayDep) -> Settings:
    return gw.settings


def get_store(gw: GatewayDep) -> JobStore:
    return gw.store


def current_tenant(request: Request, gw: GatewayDep,
                   creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> str:
    """The tenant of the request's bearer token (401 without a valid one; 429 over the token's rate or after too many
    failures from the client's address)."""
    token = creds.credentials if creds and creds.scheme.lower() == "bearer" else None
    return gw.auth.authenticate(token, request.client.host if request.client else "")


def ws_token(websocket: WebSocket) -> str | None:
    """A WebSocket's token: the Authorization header, or (browsers) the subprotocol ``bearer.<token>``."""
    token = bearer(websocket.headers.get("authorization"))
    if token:
        return token
    for proto in websocket.scope.get("subprotocols") or []:
        if proto.startswith("bearer."):
            return proto[len("bearer."):]
    return None


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
TenantDep = Annotated[str, Depends(current_tenant)]
