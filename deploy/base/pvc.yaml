# Maps and weights, shared read-only by every pod: maps/ is mounted at /models, weights/ at
# /weights. ReadOnlyMany needs storage that offers it (NFS, CephFS, a cloud file share, or a
# pre-populated PersistentVolume bound through volumeName): set storageClassName or volumeName
# in an overlay. How to fill it: ../README.md.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: posegnn-models
  labels:
    app.kubernetes.io/name: posegnn
spec:
  accessModes:
    - ReadOnlyMany
  volumeMode: Filesystem
  resources:
    requests:
      storage: 10Gi
