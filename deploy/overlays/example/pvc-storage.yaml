# A pre-populated PersistentVolume holding maps/group-a/ and weights/ (created by the cluster
# admin), bound by name; or set storageClassName to a class that provisions ReadOnlyMany.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: posegnn-models
spec:
  accessModes:
    - ReadOnlyMany
  storageClassName: ""
  volumeName: posegnn-models-group-a
  resources:
    requests:
      storage: 10Gi
