# This group's maps use ResNet50 (2048-float features; its batch-8 forward alone peaks at
# 300 MB RSS in BENCHMARKS.md, against 104 MB for Lite0) and get 4 cores, where batching pays.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: posegnn
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: posegnn
  template:
    spec:
      containers:
        - name: server
          resources:
            requests:
              cpu: "4"
              memory: 1Gi
            limits:
              memory: 2Gi
