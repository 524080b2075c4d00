# Maps and weights, shared by every pod of the group: maps/ is mounted at /models, weights/ at
# /weights. ReadWriteMany because the writer writes maps/ while the readers, on other nodes,
# read it (they mount it read-only). It needs a file system that offers it (NFS, CephFS, Azure
# Files, Amazon EFS, Filestore; a block volume offers ReadWriteOnce only), and one whose rename
# is atomic and whose readers see a renamed manifest's tensors (the server syncs them first):
# set storageClassName or bind a pre-made PersistentVolume through volumeName in an overlay.
# How to fill it: ../README.md.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: posegnn-models
  labels:
    app.kubernetes.io/name: posegnn
spec:
  accessModes:
    - ReadWriteMany
  volumeMode: Filesystem
  resources:
    requests:
      storage: 10Gi
