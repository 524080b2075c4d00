apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: posegnn
  labels:
    app.kubernetes.io/name: posegnn
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: posegnn
