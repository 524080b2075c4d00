apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
# One posegnn-server Deployment serving every map under the volume's maps/ directory.
# Overlays add a namespace, an image, a map group and sizes: see ../README.md.
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - pvc.yaml
configMapGenerator:
  # A generated name (posegnn-server-<hash>): a changed flag rolls the pods.
  - name: posegnn-server
    envs:
      - server.env
images:
  - name: posegnn
    newTag: "0.1.0"
