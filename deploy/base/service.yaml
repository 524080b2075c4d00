# The readers (component reader: not the writer, which has its own Service).
# Headless: DNS answers with every ready pod's address, so a gRPC client with the round_robin
# policy (target dns:///posegnn.<namespace>.svc:50051) spreads requests over the pods. A
# ClusterIP Service would balance connections only, and gRPC keeps one connection per client.
# Behind Envoy or a mesh (linkerd, Istio), which balance each request, use a ClusterIP instead:
# see ../README.md.
apiVersion: v1
kind: Service
metadata:
  name: posegnn
  labels:
    app.kubernetes.io/name: posegnn
    app.kubernetes.io/component: reader
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: posegnn
    app.kubernetes.io/component: reader
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
