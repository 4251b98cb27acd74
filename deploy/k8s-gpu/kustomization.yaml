# The base on NVIDIA GPUs: `kubectl apply -k deploy/k8s-gpu`.
#
# The base plus the GPU component (deploy/components/gpu, whose kustomization says what the
# cluster needs: NVIDIA's device plugin, GPU node labels and taints). With TLS and API keys as
# well: deploy/k8s-secure-gpu.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
components:
  - ../components/gpu
