# kustomize renames Services (nameSuffix in an overlay) but knows no Gateway API kind: this
# tells it that a GRPCRoute's backendRefs name Services, so they follow the rename.
nameReference:
  - kind: Service
    version: v1
    fieldSpecs:
      - kind: GRPCRoute
        group: gateway.networking.k8s.io
        path: spec/rules/backendRefs/name
