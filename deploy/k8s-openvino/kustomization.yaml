# The base on OpenVINO with bf16 inference: `kubectl apply -k deploy/k8s-openvino`.
#
# The base plus the OpenVINO component (deploy/components/openvino: deploy/Dockerfile's OpenVINO
# image, REWARD_DEVICE=openvino, REWARD_OPENVINO_PRECISION=bf16, 4 Gi of memory, a preference for
# AMX nodes). With TLS and API keys as well: deploy/k8s-secure-openvino (both components, which
# stack in either order).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
components:
  - ../components/openvino
