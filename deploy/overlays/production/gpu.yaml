# geometry and render on GPU nodes (the image built with the CUDA base, services/Dockerfile).
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: geometry
spec:
  template:
    spec:
      nodeSelector:
        nvidia.com/gpu.present: 'true'
      tolerations:
      - key: nvidia.com/gpu
        operator: Exists
        effect: NoSchedule
      containers:
      - name: geometry
        resources:
          requests:
            cpu: '2'
            memory: 4Gi
            nvidia.com/gpu: '1'
          limits:
            cpu: '4'
            memory: 8Gi
            nvidia.com/gpu: '1'
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: render
spec:
  template:
    spec:
      nodeSelector:
        nvidia.com/gpu.present: 'true'
      tolerations:
      - key: nvidia.com/gpu
        operator: Exists
        effect: NoSchedule
      containers:
      - name: render
        resources:
          requests:
            cpu: '2'
            memory: 4Gi
            nvidia.com/gpu: '1'
          limits:
            cpu: '4'
            memory: 8Gi
            nvidia.com/gpu: '1'
