# The OpenVINO component: what makes a reward-server Deployment serve on OpenVINO, this
# repository's fastest CPU path (README, "GPUs and other execution providers": 2x snake-clip's and
# 3x ViT-B/32's served throughput on a Sapphire Rapids CPU with bf16). Add it to any overlay of
# deploy/k8s (`components: [../components/openvino]`); deploy/k8s-openvino is the base plus this,
# deploy/k8s-secure-openvino the base plus this and ../secure. Not with ../gpu: both set the image
# and REWARD_DEVICE.
#
# It runs deploy/Dockerfile's OpenVINO flavour (built with ORT_PACKAGE=onnxruntime-openvino and
# ORT_VERSION=1.24.1, tagged 0.1.0-openvino; the Dockerfile's header has the command), with
# REWARD_DEVICE=auto: the image's library has OpenVINO, so the server picks OpenVINO's CPU device,
# in bf16 where the CPU has bf16 in hardware (AMX or AVX-512 BF16) and in fp32 elsewhere, and checks
# it against the CPU provider at start (openvino-env.yaml says what happens when that fails, and
# how to pin the device and precision instead). So the pods run on any x86-64 node, and *prefer*
# nodes that Node Feature Discovery labels `feature.node.kubernetes.io/cpu-cpuid.AMXBF16: "true"`,
# where bf16 pays most (openvino.yaml).
#
# What it owns: the image tag, the setting appended to env, the memory request and limit (4 Gi:
# ViT-B/32 on OpenVINO peaked at 2.4 GB, against 1.0 GB on the CPU provider), and the node
# affinity. The CPU request and limit, REWARD_THREADS (OpenVINO's own thread count here), the
# probes and everything else are the base's, so it stacks with ../secure in either order.
#
# No volume for REWARD_OPENVINO_CACHE_DIR: the image's OpenVINO (the wheel's libraries) cannot read
# its CPU model cache back, so a cache would save no start-up time (README, "OpenVINO's model
# cache").
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
images:
  # The OpenVINO image, pinned like the base's: the crate's version with an `-openvino` suffix.
  - name: reward-server
    newTag: 0.1.0-openvino
patches:
  - path: openvino-env.yaml
    target:
      kind: Deployment
      name: reward-server
  - path: openvino.yaml
    target:
      kind: Deployment
      name: reward-server
