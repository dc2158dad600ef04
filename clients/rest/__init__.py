"""The egoavatar REST client: upload a video, follow the job, download its results."""

from clients.rest.client import ApiError, EgoAvatarClient

__all__ = ["ApiError", "EgoAvatarClient"]
