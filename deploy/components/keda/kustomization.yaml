# Autoscaling of the stages with KEDA (needs KEDA >= 2.10 in the cluster, Redis 7 for consumer-group lag).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
labels:
  - pairs:
      app.kubernetes.io/part-of: egoavatar
    includeSelectors: false
resources:
  - scaledobjects.yaml
