# The server pods. CPU requests equal limits in whole cores (Guaranteed QoS, so a static CPU
# manager can pin them), and REWARD_THREADS is read from limits.cpu: ONNX Runtime's intra-op
# threads always match the cores the pod may use. Probes use Kubernetes' built-in gRPC probe
# against grpc.health.v1, which reports SERVING once both towers have loaded. No REWARD_DEVICE:
# the server's default, auto, serves this image's library (the CPU provider only) on the CPU
# provider; the openvino component sets auto explicitly, the gpu component pins cuda.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: reward-server
  labels:
    app: reward-server
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app: reward-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app: reward-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM turns health NOT_SERVING at once (readiness drops, clients move on), serves on
      # for REWARD_DRAIN_DELAY while endpoints update, then drains in-flight requests for at most
      # REWARD_SHUTDOWN_GRACE: 5 s + 20 s, inside the 30 s grace period.
      terminationGracePeriodSeconds: 30
      # The server never talks to the Kubernetes API: its own account, and no token in the pod.
      serviceAccountName: reward-server
      automountServiceAccountToken: false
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
              app: reward-server
      containers:
        - name: reward-server
          image: reward-server
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          env:
            - name: REWARD_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: reward-server
                  resource: limits.cpu
                  divisor: "1"
            - name: REWARD_MAX_CONNECTION_AGE
              value: "5m"
            - name: REWARD_MAX_BATCH
              value: "32"
            - name: REWARD_MAX_DELAY
              value: 5ms
            # Memory bounds, sized so the worst case fits the 2 Gi limit (README, "Resource
            # bounds"): M_model 1.0 GB (ViT-B/32 fp32, batch 32) + 3 x 128 MiB request messages
            # + 192 MiB decoding + (256 + 2 x 32) queued tensors x 0.6 MB + 64 MiB text cache
            # + 64 MiB runtime = 1.93 GB.
            - name: REWARD_QUEUE_SIZE
              value: "256"
            - name: REWARD_MAX_MESSAGE_BYTES
              value: "33554432"
            - name: REWARD_MAX_INFLIGHT_REQUEST_BYTES
              value: "134217728"
            - name: REWARD_MAX_DECODE_BYTES
              value: "201326592"
            - name: REWARD_TEXT_CACHE_BYTES
              value: "67108864"
            # After SIGTERM, health reports NOT_SERVING while the pod still serves for 5 s, so
            # endpoints and client-side balancers stop routing here before the drain starts.
            - name: REWARD_DRAIN_DELAY
              value: 5s
            # Well inside terminationGracePeriodSeconds (30 s) with the drain delay: in-flight
            # requests get 20 s, then whatever is left is closed and the process exits 0.
            - name: REWARD_SHUTDOWN_GRACE
              value: 20s
            # Idle ONNX Runtime threads spin briefly for new work: lower latency on dedicated
            # cores, but the spinning counts as CPU use for the HPA. Set "false" on shared cores.
            - name: REWARD_ORT_SPINNING
              value: "true"
            - name: REWARD_LISTEN
              value: 0.0.0.0:50051
            - name: REWARD_METRICS_LISTEN
              value: 0.0.0.0:9464
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 2Gi
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
