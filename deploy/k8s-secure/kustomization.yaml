# The base with TLS and API keys on: `kubectl apply -k deploy/k8s-secure`.
#
# It needs two Secrets in the namespace (the README, "Transport security", shows both):
# - reward-server-tls: tls.crt, tls.key and ca.crt, e.g. made by a cert-manager Certificate whose
#   dnsNames include `reward-server` (the name the probes check) and the Service's DNS names;
# - reward-server-api-keys: a `keys` file, one key a line
#   (`kubectl create secret generic reward-server-api-keys --from-file=keys=keys.txt`).
# Both are mounted as directories, not subPath files, so a rotated Secret reaches the pod and the
# server picks the new certificate or keys up without a restart.
# Kubernetes' built-in gRPC probe cannot speak TLS, so the probes become exec probes running the
# binary's own `reward-server health` over loopback, checking the certificate against ca.crt.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
patches:
  - path: tls-and-keys.yaml
    target:
      kind: Deployment
      name: reward-server
