# Development placeholders (EGOAVATAR_ENVIRONMENT=development accepts them; production refuses them).
---
apiVersion: v1
kind: Secret
metadata:
  name: egoavatar-secrets
  labels:
    app.kubernetes.io/part-of: egoavatar
type: Opaque
stringData:
  REDIS_PASSWORD: change-me
  EGOAVATAR_TOKENS: ''  # development: the single tenant dev, token changethis
