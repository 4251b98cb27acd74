# The GPU component: what makes a reward-server Deployment run on NVIDIA GPUs. Add it to any
# overlay of deploy/k8s (`components: [../components/gpu]`); deploy/k8s-gpu is the base plus this,
# deploy/k8s-secure-gpu the base plus this and ../components/secure.
#
# It runs deploy/Dockerfile.gpu's image (CUDA 13, cuDNN 9, onnxruntime-gpu), one whole GPU per pod,
# on nodes that have one. The cluster needs NVIDIA's device plugin, which advertises
# `nvidia.com/gpu`; the node selector is the label NVIDIA's GPU feature discovery (part of the GPU
# Operator) puts on GPU nodes, `nvidia.com/gpu.present=true`: edit it where the nodes are labelled
# otherwise (GKE: `cloud.google.com/gke-accelerator`). GPU nodes are usually tainted
# `nvidia.com/gpu` with NoSchedule (GKE does it, elsewhere the cluster's admin) so that other pods
# stay off them; the pods tolerate that taint, whatever its value.
#
# What it owns: the image tag, resources, node selector, tolerations, the GPU settings in env, the
# TensorRT cache volume and mount, and the startup probe's budget (periodSeconds,
# failureThreshold). It leaves the probes' handlers alone, so it stacks with ../secure in either
# order. Everything else is the base's: the NetworkPolicy, the headless Service, the PDB, and the
# HPA on CPU, which still tracks load because spinning is off (see gpu.yaml): image decoding,
# preprocessing and gRPC are what a GPU pod's cores do.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
images:
  # The GPU image, pinned like the base's: the crate's version with a `-cuda` suffix.
  - name: reward-server
    newTag: 0.1.0-cuda
patches:
  - path: gpu-env.yaml
    target:
      kind: Deployment
      name: reward-server
  - path: gpu.yaml
    target:
      kind: Deployment
      name: reward-server
