# One address for the group, on a Gateway the cluster admin owns (Gateway API v1.1 or later,
# standard channel: GRPCRoute is GA in gateway.networking.k8s.io/v1). posegnn-gateway is a
# placeholder, looked up in this route's namespace: name yours, and add `namespace:` when it
# lives elsewhere (its listener must then allow routes from this namespace). The listener is
# HTTP (h2c) or HTTPS; the Services' appProtocol tells the Gateway to speak h2c to the pods.
#
# This base is one group serving every map, so it needs no header: Admin calls go to the writer
# (a match naming a service outranks one that names none, in the Gateway API's precedence),
# everything else to the readers. A group overlay replaces these rules with ones keyed by the
# x-posegnn-map header (overlays/example/grpcroute-maps.yaml), so that groups sharing the
# Gateway do not take each other's requests. check-deploy validates this file offline against
# the Gateway API's schema and checks that each backend is a Service rendered beside it.
apiVersion: gateway.networking.k8s.io/v1
kind: GRPCRoute
metadata:
  name: posegnn
  labels:
    app.kubernetes.io/name: posegnn
spec:
  parentRefs:
    - name: posegnn-gateway
  rules:
    - matches:
        - method:
            service: posegnn.v1.Admin
      backendRefs:
        - name: posegnn-writer
          port: 50051
    # No matches: every other request.
    - backendRefs:
        - name: posegnn
          port: 50051
