# A small cluster (kind, minikube): model-free stages, development settings, small requests, no autoscaling.
#   kubectl apply -k deploy/overlays/dev
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: egoavatar-dev
resources:
  - ../../base
  - secret.yaml
patches:
  - path: config.yaml
  - target:
      kind: Deployment
      labelSelector: app.kubernetes.io/component=stage
    patch: |
      - op: replace
        path: /spec/template/spec/containers/0/resources
        value:
          requests: {cpu: 100m, memory: 256Mi}
          limits: {cpu: "1", memory: 1Gi}
