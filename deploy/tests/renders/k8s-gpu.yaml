# `kubectl kustomize deploy/k8s-gpu` (kustomize v5.5.0) as it rendered before the overlay became the base
# plus deploy/components/gpu: test_overlay_renders.py holds the overlay to it. After a deliberate
# change to the base or the component, check the diff and refreeze (keeping this header):
#   { grep '^#' deploy/tests/renders/k8s-gpu.yaml; kubectl kustomize deploy/k8s-gpu; } > deploy/tests/renders/k8s-gpu.yaml.new && mv deploy/tests/renders/k8s-gpu.yaml.new deploy/tests/renders/k8s-gpu.yaml
apiVersion: v1
automountServiceAccountToken: false
kind: ServiceAccount
metadata:
  labels:
    app.kubernetes.io/name: reward-server
    app.kubernetes.io/part-of: reward-server
  name: reward-server
---
apiVersion: v1
kind: Service
metadata:
  labels:
    app: reward-server
    app.kubernetes.io/name: reward-server
    app.kubernetes.io/part-of: reward-server
  name: reward-server
spec:
  clusterIP: None
  ports:
  - appProtocol: grpc
    name: grpc
    port: 50051
    protocol: TCP
    targetPort: grpc
  - name: metrics
    port: 9464
    protocol: TCP
    targetPort: metrics
  selector:
    app: reward-server
---
apiVersion: apps/v1
kind: Deployment
metadata:
  labels:
    app: reward-server
    app.kubernetes.io/name: reward-server
    app.kubernetes.io/part-of: reward-server
  name: reward-server
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app: reward-server
  strategy:
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
    type: RollingUpdate
  template:
    metadata:
      annotations:
        prometheus.io/path: /metrics
        prometheus.io/port: "9464"
        prometheus.io/scrape: "true"
      labels:
        app: reward-server
    spec:
      automountServiceAccountToken: false
      containers:
      - env:
        - name: REWARD_THREADS
          valueFrom:
            resourceFieldRef:
              containerName: reward-server
              divisor: "1"
              resource: limits.cpu
        - name: REWARD_MAX_CONNECTION_AGE
          value: 5m
        - name: REWARD_MAX_BATCH
          value: "128"
        - name: REWARD_MAX_DELAY
          value: 5ms
        - name: REWARD_QUEUE_SIZE
          value: "512"
        - name: REWARD_MAX_MESSAGE_BYTES
          value: "33554432"
        - name: REWARD_MAX_INFLIGHT_REQUEST_BYTES
          value: "134217728"
        - name: REWARD_MAX_DECODE_BYTES
          value: "201326592"
        - name: REWARD_TEXT_CACHE_BYTES
          value: "67108864"
        - name: REWARD_DRAIN_DELAY
          value: 5s
        - name: REWARD_SHUTDOWN_GRACE
          value: 20s
        - name: REWARD_ORT_SPINNING
          value: "false"
        - name: REWARD_LISTEN
          value: 0.0.0.0:50051
        - name: REWARD_METRICS_LISTEN
          value: 0.0.0.0:9464
        - name: REWARD_DEVICE
          value: cuda
        - name: REWARD_TRT_ENGINE_CACHE
          value: /var/cache/reward-server/tensorrt
        image: reward-server:0.1.0-cuda
        imagePullPolicy: IfNotPresent
        livenessProbe:
          failureThreshold: 3
          grpc:
            port: 50051
          periodSeconds: 10
          timeoutSeconds: 5
        name: reward-server
        ports:
        - containerPort: 50051
          name: grpc
          protocol: TCP
        - containerPort: 9464
          name: metrics
          protocol: TCP
        readinessProbe:
          failureThreshold: 2
          grpc:
            port: 50051
          periodSeconds: 5
          timeoutSeconds: 2
        resources:
          limits:
            cpu: "4"
            memory: 6Gi
            nvidia.com/gpu: 1
          requests:
            cpu: "4"
            memory: 6Gi
            nvidia.com/gpu: 1
        securityContext:
          allowPrivilegeEscalation: false
          capabilities:
            drop:
            - ALL
          readOnlyRootFilesystem: true
        startupProbe:
          failureThreshold: 120
          grpc:
            port: 50051
          periodSeconds: 5
        volumeMounts:
        - mountPath: /var/cache/reward-server/tensorrt
          name: tensorrt-cache
      nodeSelector:
        nvidia.com/gpu.present: "true"
      securityContext:
        runAsGroup: 10001
        runAsNonRoot: true
        runAsUser: 10001
        seccompProfile:
          type: RuntimeDefault
      serviceAccountName: reward-server
      terminationGracePeriodSeconds: 30
      tolerations:
      - effect: NoSchedule
        key: nvidia.com/gpu
        operator: Exists
      topologySpreadConstraints:
      - labelSelector:
          matchLabels:
            app: reward-server
        maxSkew: 1
        topologyKey: kubernetes.io/hostname
        whenUnsatisfiable: ScheduleAnyway
      volumes:
      - emptyDir:
          sizeLimit: 4Gi
        name: tensorrt-cache
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  labels:
    app: reward-server
    app.kubernetes.io/name: reward-server
    app.kubernetes.io/part-of: reward-server
  name: reward-server
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app: reward-server
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  labels:
    app: reward-server
    app.kubernetes.io/name: reward-server
    app.kubernetes.io/part-of: reward-server
  name: reward-server
spec:
  behavior:
    scaleDown:
      policies:
      - periodSeconds: 120
        type: Pods
        value: 1
      stabilizationWindowSeconds: 300
    scaleUp:
      policies:
      - periodSeconds: 60
        type: Pods
        value: 2
      stabilizationWindowSeconds: 30
  maxReplicas: 10
  metrics:
  - resource:
      name: cpu
      target:
        averageUtilization: 70
        type: Utilization
    type: Resource
  minReplicas: 2
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: reward-server
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  labels:
    app.kubernetes.io/name: reward-server
    app.kubernetes.io/part-of: reward-server
  name: reward-server
spec:
  ingress:
  - from:
    - namespaceSelector: {}
      podSelector:
        matchLabels:
          reward-server/client: "true"
    ports:
    - port: grpc
      protocol: TCP
  - from:
    - namespaceSelector:
        matchLabels:
          kubernetes.io/metadata.name: monitoring
    ports:
    - port: metrics
      protocol: TCP
  podSelector:
    matchLabels:
      app: reward-server
  policyTypes:
  - Ingress
