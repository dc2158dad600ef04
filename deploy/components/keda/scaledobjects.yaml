# KEDA: each stage scales on its Redis Streams consumer-group lag (XINFO GROUPS, Redis 7), of uploads (ea:in:...)
# and of live sessions (ea:in:...:live) alike. The stateful stages
# (ik, geometry) read 8 partition streams per class, one trigger each (the HPA takes the largest), and never need more
# than 8 replicas: a partition is leased by one worker at a time. The address assumes namespace egoavatar.
---
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: egoavatar-redis
spec:
  secretTargetRef:
  - parameter: password
    name: egoavatar-secrets
    key: REDIS_PASSWORD
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: pose
spec:
  scaleTargetRef:
    name: pose
  minReplicaCount: 1
  maxReplicaCount: 16
  pollingInterval: 5
  cooldownPeriod: 120
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleDown:
          stabilizationWindowSeconds: 120
          policies:
          - type: Pods
            value: 1
            periodSeconds: 60
  triggers:
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:pose
      consumerGroup: pose
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:pose:live
      consumerGroup: pose
      lagCount: '8'
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: ik
spec:
  scaleTargetRef:
    name: ik
  minReplicaCount: 1
  maxReplicaCount: 8
  pollingInterval: 5
  cooldownPeriod: 120
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleDown:
          stabilizationWindowSeconds: 120
          policies:
          - type: Pods
            value: 1
            periodSeconds: 60
  triggers:
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:0
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:0:live
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:1
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:1:live
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:2
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:2:live
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:3
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:3:live
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:4
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:4:live
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:5
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:5:live
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:6
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:6:live
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:7
      consumerGroup: ik
      lagCount: '16'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:ik:7:live
      consumerGroup: ik
      lagCount: '16'
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: geometry
spec:
  scaleTargetRef:
    name: geometry
  minReplicaCount: 1
  maxReplicaCount: 8
  pollingInterval: 5
  cooldownPeriod: 120
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleDown:
          stabilizationWindowSeconds: 120
          policies:
          - type: Pods
            value: 1
            periodSeconds: 60
  triggers:
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:0
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:0:live
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:1
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:1:live
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:2
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:2:live
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:3
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:3:live
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:4
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:4:live
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:5
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:5:live
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:6
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:6:live
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:7
      consumerGroup: geometry
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:geometry:7:live
      consumerGroup: geometry
      lagCount: '8'
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: render
spec:
  scaleTargetRef:
    name: render
  minReplicaCount: 1
  maxReplicaCount: 16
  pollingInterval: 5
  cooldownPeriod: 120
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleDown:
          stabilizationWindowSeconds: 120
          policies:
          - type: Pods
            value: 1
            periodSeconds: 60
  triggers:
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:render
      consumerGroup: render
      lagCount: '8'
  - type: redis-streams
    authenticationRef:
      name: egoavatar-redis
    metadata:
      address: redis.egoavatar.svc.cluster.local:6379
      stream: ea:in:render:live
      consumerGroup: render
      lagCount: '8'
