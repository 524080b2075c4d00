apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
# posegnn-server for every map under the volume's maps/ directory: readers (Deployment,
# headless Service, autoscaler, budget), one writer (Deployment, Service), the claim they share
# and a GRPCRoute in front. Overlays add a namespace, an image, a map group, its map ids and
# sizes: see ../README.md.
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - writer-deployment.yaml
  - writer-service.yaml
  - pvc.yaml
  - grpcroute.yaml
configurations:
  - kustomizeconfig.yaml
configMapGenerator:
  # A generated name (posegnn-server-<hash>): a changed flag rolls the pods.
  - name: posegnn-server
    envs:
      - server.env
images:
  - name: posegnn
    newTag: "0.1.0"
