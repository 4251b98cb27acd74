# Scale on CPU: inference is CPU-bound and every pod's threads match its cores. Scale-down is
# slow because each new pod pays model loading, and clients only find new pods when they
# re-resolve DNS (see the README's "Scaling out").
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: reward-server
  labels:
    app: reward-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: reward-server
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
