# Settings for every service (EGOAVATAR_*). The secrets (Secret egoavatar-secrets: REDIS_PASSWORD,
# EGOAVATAR_TOKENS) are not part of the base: an overlay that rendered them would overwrite the operator's
# real Secret on every `kubectl apply -k`. Production: create it out of band (deploy/README.md);
# the dev overlay ships placeholders (overlays/dev/secret.yaml).
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: egoavatar-config
data:
  EGOAVATAR_ENVIRONMENT: production
  EGOAVATAR_PARTITIONS: '8'
  EGOAVATAR_LOG_LEVEL: INFO
  EGOAVATAR_GRPC_HOST: 0.0.0.0
  EGOAVATAR_METRICS_PORT: '9100'
  EGOAVATAR_ORT_THREADS: '1'
  EGOAVATAR_TORCH_THREADS: '1'
  EGOAVATAR_HTTP_HOST: 0.0.0.0
  EGOAVATAR_HTTP_PORT: '8000'
  EGOAVATAR_HEADSET_PORT: '50051'
  EGOAVATAR_DATA_DIR: /data/jobs
  NUMBA_CACHE_DIR: /tmp/numba-cache
