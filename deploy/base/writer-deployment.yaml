# The writer: the one pod of the group that takes Admin/AddImages and RemoveImages (the route
# sends it every posegnn.v1.Admin call). It serves the same maps as a reader, from the same
# claim, with the maps directory writable: an update builds the map's next version beside the
# served one and commits it by renaming its manifest, and every reader swaps to it within
# POSEGNN_WATCH_INTERVAL_SECONDS. Weights stay read-only.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: posegnn-writer
  labels:
    app.kubernetes.io/name: posegnn
    app.kubernetes.io/component: writer
spec:
  # One writer: more would only take turns on the lease. Not under the autoscaler or the
  # readers' budget (their selectors name component reader).
  replicas: 1
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: posegnn
      app.kubernetes.io/component: writer
  strategy:
    # The old writer pod is gone before the new one starts, so a rollout never runs two. An
    # eviction, a drain or a lost node replaces the pod without waiting for the old one to end:
    # there the lease in the map directory (.writer.lease) is what refuses the second writer
    # (ABORTED) until the first one's lease lapses.
    type: Recreate
  template:
    metadata:
      labels:
        app.kubernetes.io/name: posegnn
        app.kubernetes.io/component: writer
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # As the readers': preStop (5 s) + POSEGNN_SHUTDOWN_GRACE_MS (10 s) + margin. An update
      # still streaming when the grace ends is cut before its commit: the map keeps its
      # previous version and the lease lapses after POSEGNN_WRITER_LEASE_SECONDS.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      # Service links would inject POSEGNN_*_SERVICE_HOST/_PORT variables (posegnn-writer is a
      # Service name too): the prefix the server reads its flags from.
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: server
          image: posegnn
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef:
                name: posegnn-server
          # env wins over envFrom: the flags the writer does not share with the readers.
          env:
            - name: POSEGNN_READ_ONLY
              value: "false"
            # The lease's holder, named in the ABORTED a second writer gets.
            - name: POSEGNN_INSTANCE
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          # The readers' sizes (deployment.yaml; requests.cpu = RAYON_NUM_THREADS, shared
          # through the ConfigMap) with more memory: during an update the map's next version is
          # built beside the served one, so the peak is about the served maps plus the largest
          # map again. Raise the limit with the group's largest map.
          resources:
            requests:
              cpu: "2"
              memory: 768Mi
            limits:
              memory: 1536Mi
          # The readers' probes: the writer loads and warms up the same maps.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: posegnn.v1.Relocalizer
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          # The root filesystem stays read-only: the server writes only under /models.
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              subPath: maps
            - name: models
              mountPath: /weights
              subPath: weights
              readOnly: true
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: posegnn-models
