# egoavatar base: Redis, the four stages and the gateway (kustomize build deploy/overlays/<env>).

apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
- pairs:
    app.kubernetes.io/part-of: egoavatar
  includeSelectors: false
resources:
- config.yaml
- redis.yaml
- pose.yaml
- ik.yaml
- geometry.yaml
- render.yaml
- gateway.yaml
- networkpolicy.yaml
images:
- name: egoavatar
  newName: egoavatar
  newTag: 0.1.0
