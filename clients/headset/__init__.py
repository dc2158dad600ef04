"""The egoavatar headset client: streams ego video over gRPC Headset.Stream and measures latency."""

from clients.headset.client import StreamStats, stream

__all__ = ["StreamStats", "stream"]
