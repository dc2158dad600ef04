"""Gateway configuration, errors, auth and metrics."""
