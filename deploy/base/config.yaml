# Settings for every service (EGOAVATAR_*) and the secrets. The Secret's values are placeholders: the gateway
# refuses to start in production with them; create the real one out of band (see deploy/README.md).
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
---
apiVersion: v1
kind: Secret
metadata:
  name: egoavatar-secrets
type: Opaque
stringData:
  REDIS_PASSWORD: change-me
  EGOAVATAR_TOKENS: ''
