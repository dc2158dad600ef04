# Strategic-merge patch of the base ConfigMap.
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: egoavatar-config
data:
  EGOAVATAR_ENVIRONMENT: development
  EGOAVATAR_PASSTHROUGH: '1'
  EGOAVATAR_LOG_LEVEL: DEBUG
