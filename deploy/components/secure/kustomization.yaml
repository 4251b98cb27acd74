# The secure component: TLS and API keys on a reward-server Deployment. Add it to any overlay of
# deploy/k8s (`components: [../components/secure]`); deploy/k8s-secure is the base plus this,
# deploy/k8s-secure-gpu the base plus this and ../components/gpu.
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
#
# What it owns: the Secret volumes and mounts, fsGroup, the TLS and key env, and each probe's
# handler and timeoutSeconds. It leaves the probes' periodSeconds and failureThreshold alone, so
# it stacks with ../gpu in either order.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: tls-and-keys-env.yaml
    target:
      kind: Deployment
      name: reward-server
  - path: tls-and-keys.yaml
    target:
      kind: Deployment
      name: reward-server
