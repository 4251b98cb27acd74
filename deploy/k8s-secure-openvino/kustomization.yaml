# The base on OpenVINO with TLS and API keys on: `kubectl apply -k deploy/k8s-secure-openvino`.
#
# The base plus both components: deploy/components/openvino (the OpenVINO image,
# REWARD_DEVICE=auto, 4 Gi of memory, a preference for AMX nodes) and deploy/components/secure (the
# reward-server-tls and reward-server-api-keys Secrets mounted, TLS and key flags, exec probes
# running `reward-server health` over TLS). They own different fields, so the order below does
# not change the render. The cluster needs the two Secrets.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
components:
  - ../components/openvino
  - ../components/secure
