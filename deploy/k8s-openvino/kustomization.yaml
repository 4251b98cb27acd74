# The base on OpenVINO: `kubectl apply -k deploy/k8s-openvino`.
#
# The base plus the OpenVINO component (deploy/components/openvino: deploy/Dockerfile's OpenVINO
# image, REWARD_DEVICE=auto, which serves there on OpenVINO in bf16 where the CPU has it in
# hardware and in fp32 elsewhere, 4 Gi of memory, a preference for AMX nodes). With TLS and API
# keys as well: deploy/k8s-secure-openvino (both components, which stack in either order).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
components:
  - ../components/openvino
