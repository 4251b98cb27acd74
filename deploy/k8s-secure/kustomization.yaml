# The base with TLS and API keys on: `kubectl apply -k deploy/k8s-secure`.
#
# The base plus the secure component (deploy/components/secure, whose kustomization names the two
# Secrets it needs in the namespace: reward-server-tls and reward-server-api-keys). On GPUs:
# deploy/k8s-secure-gpu.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
components:
  - ../components/secure
