# This group's maps, by the x-posegnn-map header every client sends (the server refuses one that
# disagrees with the request's map_id, so routing on it cannot serve another map's pose). One
# match per map, in both rules; a map added to the group is added here too. Exact is the
# Gateway API's core header match; type: RegularExpression (value "redkitchen|chess") is shorter
# for many maps but implementation-specific (each Gateway has its own regex dialect, some none).
# A route holds at most 16 rules, 64 matches per rule and 128 in all: about 60 maps a group with
# Exact. The rules replace the base's whole list (kustomize merges a custom resource's lists by
# replacing them); backendRefs name the base's Services and follow the name suffix.
apiVersion: gateway.networking.k8s.io/v1
kind: GRPCRoute
metadata:
  name: posegnn
spec:
  rules:
    # Admin calls to the writer. They also match the readers' rule below; this one wins, as a
    # match naming a service outranks one naming none. ReloadMaps has no map id: the group
    # header (a name only the route reads; the server ignores it) reaches this group's writer.
    - matches:
        - method:
            service: posegnn.v1.Admin
          headers:
            - name: x-posegnn-map
              value: redkitchen
        - method:
            service: posegnn.v1.Admin
          headers:
            - name: x-posegnn-map
              value: chess
        - method:
            service: posegnn.v1.Admin
          headers:
            - name: x-posegnn-group
              value: group-a
      backendRefs:
        - name: posegnn-writer
          port: 50051
    # Everything else for these maps to the readers. ListMaps has no map id and lists the maps
    # of the group it reaches: sent with x-posegnn-group (or any of the group's map headers) it
    # lists this group; without a header it matches no group's rule (../../README.md).
    - matches:
        - headers:
            - name: x-posegnn-map
              value: redkitchen
        - headers:
            - name: x-posegnn-map
              value: chess
        - method:
            service: posegnn.v1.Relocalizer
            method: ListMaps
          headers:
            - name: x-posegnn-group
              value: group-a
      backendRefs:
        - name: posegnn
          port: 50051
