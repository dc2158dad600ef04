"""The /v1 API router."""

from fastapi import APIRouter

from services.gateway.api.routes import avatars, jobs, sessions

api_router = APIRouter(prefix="/v1")
api_router.include_router(jobs.router)
api_router.include_router(avatars.router)
api_router.include_router(sessions.router)
