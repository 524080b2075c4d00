# The readers: every replica serves Localize, ListMaps, GetMap and ReloadMaps from the maps volume
# mounted read-only, follows the writer's commits by itself (POSEGNN_WATCH_INTERVAL_SECONDS) and
# refuses AddImages / RemoveImages (POSEGNN_READ_ONLY=true in server.env): those go to the one
# writer (writer-deployment.yaml), which the route sends every Admin call to.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: posegnn
  labels:
    app.kubernetes.io/name: posegnn
    app.kubernetes.io/component: reader
spec:
  # No spec.replicas: the HorizontalPodAutoscaler owns it (an applied replicas field would
  # reset a scaled-out Deployment on every apply).
  revisionHistoryLimit: 5
  # The component keeps the writer's pod out of this Deployment, its Service, budget and spread.
  selector:
    matchLabels:
      app.kubernetes.io/name: posegnn
      app.kubernetes.io/component: reader
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod must have loaded its maps (readiness) before an old one goes.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: posegnn
        app.kubernetes.io/component: reader
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # preStop (5 s) + POSEGNN_SHUTDOWN_GRACE_MS (10 s) + margin; the kubelet kills at this.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      # Service links would inject POSEGNN_*_SERVICE_HOST/_PORT variables for every Service
      # whose name starts with posegnn: the prefix the server reads its flags from.
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: posegnn
              app.kubernetes.io/component: reader
      containers:
        - name: server
          image: posegnn
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef:
                name: posegnn-server
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          # BENCHMARKS.md: EfficientNet-Lite0 with a 30-image map peaks at 247 MB RSS with
          # batching (136 MB without), and the backbone keeps 2 cores busy. Each training image
          # adds ~6.7 KiB (a 2x10^4-image map: 175 MiB serving, 303 MiB peak under load); with
          # geometry ~7.2 KiB resident, its ~125 KiB memory-mapped (10^5 images: 0.81 GB
          # resident after 200 queries, ../README.md).
          # No CPU limit: throttling would add latency; RAYON_NUM_THREADS bounds the backbone.
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              memory: 1Gi
          # Native gRPC probes (GA in Kubernetes 1.27) against grpc.health.v1, which says
          # NOT_SERVING until the maps are loaded and warmed up, and again once shutdown begins.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            # 5 minutes. Maps above POSEGNN_HNSW_THRESHOLD build their index at load (24 s at
            # 10^4 images, ~10 min at 10^5 on two cores): raise it for those.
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
            # Lets endpoints and DNS drop the pod before SIGTERM makes the server refuse work.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          # Read-only twice over (here and on the claim below): a reader never writes the maps
          # directory, whatever its flags say.
          volumeMounts:
            - name: models
              mountPath: /models
              subPath: maps
              readOnly: true
            - name: models
              mountPath: /weights
              subPath: weights
              readOnly: true
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: posegnn-models
            readOnly: true
