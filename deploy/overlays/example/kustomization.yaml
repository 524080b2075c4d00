apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
# One map group ("group-a": the maps under maps/group-a/ on the volume) as its own readers
# (Deployment, Service, autoscaler, budget), writer (Deployment, Service), claim and GRPCRoute,
# all named *-group-a. Copy this directory per group, with the group's map ids in
# grpcroute-maps.yaml (check-deploy refuses a map id routed by two groups).
# The namespace is not created here (deleting one group must not delete it):
#   kubectl create namespace posegnn
namespace: posegnn
nameSuffix: -group-a
resources:
  - ../../base
# Groups share a namespace, so each needs a selector label of its own: without it one group's
# Services, budget and spread constraints would count the other groups' pods.
labels:
  - pairs:
      app.kubernetes.io/instance: group-a
    includeSelectors: true
images:
  - name: posegnn
    newName: registry.example.com/posegnn
    newTag: "0.1.0"
configMapGenerator:
  - name: posegnn-server
    behavior: merge
    literals:
      - POSEGNN_MAPS=/models/group-a
      # Matches requests.cpu in deployment-resources.yaml.
      - RAYON_NUM_THREADS=4
# Replicas through the autoscaler's bounds, not the `replicas:` field: the HPA owns
# spec.replicas, and a fixed value would reset a scaled-out group on every apply.
patches:
  - path: deployment-resources.yaml
  - path: writer-resources.yaml
  - path: hpa-replicas.yaml
  - path: pvc-storage.yaml
  - path: grpcroute-maps.yaml
