"""The egoavatar gateway: REST jobs, the gRPC Headset stream, the web page (FastAPI + grpcio)."""
