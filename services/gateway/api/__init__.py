"""The REST / WebSocket API (routers per resource under ``routes``)."""
