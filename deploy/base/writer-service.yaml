# The writer's address, for the route's Admin rule (and for an operator's posegnn-map push). A
# ClusterIP: one pod, nothing to balance, a stable address across its restarts, and a backend
# every Gateway implementation accepts (some refuse headless Services).
apiVersion: v1
kind: Service
metadata:
  name: posegnn-writer
  labels:
    app.kubernetes.io/name: posegnn
    app.kubernetes.io/component: writer
spec:
  selector:
    app.kubernetes.io/name: posegnn
    app.kubernetes.io/component: writer
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # The Gateway speaks HTTP/2 without TLS to the pod.
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
