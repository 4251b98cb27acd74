# Voluntary disruptions (node drains, upgrades) take at most one pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: reward-server
  labels:
    app: reward-server
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app: reward-server
