"""The distributed pipeline: stage objects, Redis Streams transport, workers and gRPC services."""
