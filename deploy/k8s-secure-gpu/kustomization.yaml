# The base on NVIDIA GPUs with TLS and API keys on: `kubectl apply -k deploy/k8s-secure-gpu`.
#
# The base plus both components: deploy/components/gpu (the GPU image, one GPU per pod on GPU
# nodes, CUDA, GPU-sized batches and memory, the TensorRT engine cache, a ten-minute startup
# budget) and deploy/components/secure (the reward-server-tls and reward-server-api-keys Secrets
# mounted, TLS and key flags, exec probes running `reward-server health` over TLS). Each owns
# different fields (the GPU the startup probe's budget, the secure one every probe's handler), so
# the order below does not change the render. The cluster needs what both ask for: NVIDIA's
# device plugin and GPU node labels, and the two Secrets.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
components:
  - ../components/gpu
  - ../components/secure
