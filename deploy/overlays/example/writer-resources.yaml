# The writer runs the same backbone (ResNet50, 4 cores: RAYON_NUM_THREADS is shared through the
# ConfigMap) on each added image, and holds the updated map's next version beside the served
# ones: the readers' sizes with the limit raised by about the largest map.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: posegnn-writer
spec:
  template:
    spec:
      containers:
        - name: server
          resources:
            requests:
              cpu: "4"
              memory: 1536Mi
            limits:
              memory: 3Gi
