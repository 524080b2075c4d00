# Scales the readers; the writer stays at one replica.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: posegnn
  labels:
    app.kubernetes.io/name: posegnn
    app.kubernetes.io/component: reader
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: posegnn
  minReplicas: 2
  maxReplicas: 10
  metrics:
    # The backbone is CPU-bound: answers/s flattens once the requested cores are busy.
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # A new pod costs a map load and warm-up: do not give pods back on a short lull.
      stabilizationWindowSeconds: 300
