# The gateway is the only Service exposed outside the cluster.
---
apiVersion: v1
kind: Service
metadata:
  name: gateway
spec:
  type: LoadBalancer
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gateway
spec:
  template:
    spec:
      containers:
      - name: gateway
        resources:
          requests:
            cpu: '2'
            memory: 2Gi
          limits:
            cpu: '4'
            memory: 6Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gateway-jobs
spec:
  resources:
    requests:
      storage: 200Gi
