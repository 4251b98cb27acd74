# The base on NVIDIA GPUs: `kubectl apply -k deploy/k8s-gpu`.
#
# It runs deploy/Dockerfile.gpu's image (CUDA 13, cuDNN 9, onnxruntime-gpu), one whole GPU per pod,
# on nodes that have one. The cluster needs NVIDIA's device plugin, which advertises
# `nvidia.com/gpu`; the node selector is the label NVIDIA's GPU feature discovery (part of the GPU
# Operator) puts on GPU nodes, `nvidia.com/gpu.present=true`: edit it where the nodes are labelled
# otherwise (GKE: `cloud.google.com/gke-accelerator`). GPU nodes are usually tainted
# `nvidia.com/gpu` with NoSchedule (GKE does it, elsewhere the cluster's admin) so that other pods
# stay off them; the pods tolerate that taint, whatever its value.
# Everything else is the base's: the NetworkPolicy, the headless Service, the PDB, and the HPA on
# CPU, which still tracks load because spinning is off (see gpu.yaml): image decoding,
# preprocessing and gRPC are what a GPU pod's cores do.
# TLS and API keys: deploy/k8s-secure patches the same lists (volumes, volumeMounts, the probes),
# and a JSON patch's `add` of a list replaces it, so the two patches do not stack; a GPU
# deployment with TLS needs an overlay that merges both (none is shipped yet).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../k8s
images:
  # The GPU image, pinned like the base's: the crate's version with a `-cuda` suffix.
  - name: reward-server
    newTag: 0.1.0-cuda
patches:
  - path: gpu.yaml
    target:
      kind: Deployment
      name: reward-server
