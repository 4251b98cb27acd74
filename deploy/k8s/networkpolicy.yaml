# Only training workers reach the gRPC port, and only Prometheus the metrics port. Label the
# worker pods `reward-server/client: "true"` (in any namespace) and run Prometheus in a namespace
# called `monitoring`, or edit the selectors. Kubelet probes are not subject to the policy.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: reward-server
spec:
  podSelector:
    matchLabels:
      app: reward-server
  policyTypes:
    - Ingress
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
