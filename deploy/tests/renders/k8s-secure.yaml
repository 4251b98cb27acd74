# `kubectl kustomize deploy/k8s-secure` (kustomize v5.5.0) as it rendered before the overlay became the base
# plus deploy/components/secure: test_overlay_renders.py holds the overlay to it. After a deliberate
# change to the base or the component, check the diff and refreeze (keeping this header):
#   { grep '^#' deploy/tests/renders/k8s-secure.yaml; kubectl kustomize deploy/k8s-secure; } > deploy/tests/renders/k8s-secure.yaml.new && mv deploy/tests/renders/k8s-secure.yaml.new deploy/tests/renders/k8s-secure.yaml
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
          value: "32"
        - name: REWARD_MAX_DELAY
          value: 5ms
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
        - name: REWARD_DRAIN_DELAY
          value: 5s
        - name: REWARD_SHUTDOWN_GRACE
          value: 20s
        - name: REWARD_ORT_SPINNING
          value: "true"
        - name: REWARD_LISTEN
          value: 0.0.0.0:50051
        - name: REWARD_METRICS_LISTEN
          value: 0.0.0.0:9464
        - name: REWARD_TLS_CERT
          value: /etc/reward-server/tls/tls.crt
        - name: REWARD_TLS_KEY
          value: /etc/reward-server/tls/tls.key
        - name: REWARD_API_KEY_FILE
          value: /etc/reward-server/api-keys/keys
        image: reward-server:0.1.0
        imagePullPolicy: IfNotPresent
        livenessProbe:
          exec:
            command:
            - reward-server
            - health
            - --server
            - 127.0.0.1:50051
            - --tls-ca
            - /etc/reward-server/tls/ca.crt
            - --tls-server-name
            - reward-server
            - --timeout
            - 4s
          failureThreshold: 3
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
          exec:
            command:
            - reward-server
            - health
            - --server
            - 127.0.0.1:50051
            - --tls-ca
            - /etc/reward-server/tls/ca.crt
            - --tls-server-name
            - reward-server
            - --timeout
            - 2s
          failureThreshold: 2
          periodSeconds: 5
          timeoutSeconds: 3
        resources:
          limits:
            cpu: "2"
            memory: 2Gi
          requests:
            cpu: "2"
            memory: 2Gi
        securityContext:
          allowPrivilegeEscalation: false
          capabilities:
            drop:
            - ALL
          readOnlyRootFilesystem: true
        startupProbe:
          exec:
            command:
            - reward-server
            - health
            - --server
            - 127.0.0.1:50051
            - --tls-ca
            - /etc/reward-server/tls/ca.crt
            - --tls-server-name
            - reward-server
            - --timeout
            - 2s
          failureThreshold: 60
          periodSeconds: 2
          timeoutSeconds: 3
        volumeMounts:
        - mountPath: /etc/reward-server/tls
          name: tls
          readOnly: true
        - mountPath: /etc/reward-server/api-keys
          name: api-keys
          readOnly: true
      securityContext:
        fsGroup: 10001
        runAsGroup: 10001
        runAsNonRoot: true
        runAsUser: 10001
        seccompProfile:
          type: RuntimeDefault
      serviceAccountName: reward-server
      terminationGracePeriodSeconds: 30
      topologySpreadConstraints:
      - labelSelector:
          matchLabels:
            app: reward-server
        maxSkew: 1
        topologyKey: kubernetes.io/hostname
        whenUnsatisfiable: ScheduleAnyway
      volumes:
      - name: tls
        secret:
          defaultMode: 288
          secretName: reward-server-tls
      - name: api-keys
        secret:
          defaultMode: 288
          secretName: reward-server-api-keys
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
