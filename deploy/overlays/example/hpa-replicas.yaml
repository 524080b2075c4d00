apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: posegnn
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: posegnn
  minReplicas: 3
  maxReplicas: 12
