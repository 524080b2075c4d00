# A pre-populated PersistentVolume holding maps/group-a/ and weights/ (created by the cluster
# admin, on a file system offering ReadWriteMany: NFS, CephFS, a cloud file share), bound by
# name; or set storageClassName to a class that provisions ReadWriteMany. maps/group-a/ must be
# writable by uid 10001 (the writer's), everything readable by it.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: posegnn-models
spec:
  accessModes:
    - ReadWriteMany
  storageClassName: ""
  volumeName: posegnn-models-group-a
  resources:
    requests:
      storage: 10Gi
