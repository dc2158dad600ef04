# Production: autoscaled stages (KEDA), GPU nodes for geometry and render, the gateway behind a LoadBalancer.
# Create the egoavatar-secrets Secret (REDIS_PASSWORD, EGOAVATAR_TOKENS) before applying; see deploy/README.md.

apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: egoavatar
resources:
- ../../base
components:
- ../../components/keda
images:
- name: egoavatar
  newName: registry.example.com/egoavatar
  newTag: 0.1.0
patches:
- path: gpu.yaml
- path: gateway.yaml
