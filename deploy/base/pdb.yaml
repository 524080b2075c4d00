# The readers only: a budget of maxUnavailable 0 on the single writer would block every node
# drain, and a drained writer costs only a pause of Admin calls (readers keep serving).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: posegnn
  labels:
    app.kubernetes.io/name: posegnn
    app.kubernetes.io/component: reader
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: posegnn
      app.kubernetes.io/component: reader
