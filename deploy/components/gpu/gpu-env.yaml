# JSON patch (RFC 6902) of the base Deployment's env: CUDA and GPU-sized batches. A JSON patch
# rather than a strategic merge, which would move every variable it names to the front of the
# list: this one changes values in place and appends, so the base's order is kept. Values in the
# base's list are replaced by index; each replacement is guarded by a `test` of the variable's
# name, so a reordered base makes the patch fail instead of changing the wrong variable. New
# variables are appended (`/-`), as the secure component's are, so the two stack in either order.
#
# On a GPU, batches are cheap: 128 images cost little more than 32, so --max-batch goes to the
# server's GPU default (the base sets 32 for 2 CPU cores) and the queue holds four batches.
- op: test
  path: /spec/template/spec/containers/0/env/2/name
  value: REWARD_MAX_BATCH
- op: replace
  path: /spec/template/spec/containers/0/env/2/value
  value: "128"
- op: test
  path: /spec/template/spec/containers/0/env/4/name
  value: REWARD_QUEUE_SIZE
- op: replace
  path: /spec/template/spec/containers/0/env/4/value
  value: "512"
# The intra-op threads only run what the GPU providers leave to the CPU; spinning would burn the
# pod's cores and make the HPA's CPU figure mean nothing.
- op: test
  path: /spec/template/spec/containers/0/env/11/name
  value: REWARD_ORT_SPINNING
- op: replace
  path: /spec/template/spec/containers/0/env/11/value
  value: "false"
# CUDA on the pod's GPU (the device plugin makes it GPU 0 inside the container), explicitly: not
# the image's default, auto, which falls back to the CPU provider with a warning when the GPU, its
# driver or CUDA's start is missing, or when CUDA's output fails the start-up check against the CPU
# provider (--min-fidelity). A pod that asked for a GPU and silently runs on its 4 cores is worse
# than one that fails: it holds a whole GPU idle, serves batches of 128 at a tenth of the speed
# behind a passing readiness probe, and its busy cores make the HPA add more such pods (and take
# more GPUs). With an explicit `cuda` and no CPU after it, such a pod stops at start-up with one
# line saying why and crash-loops visibly. Set "tensorrt" for TensorRT in an image that has
# TensorRT 10 (deploy/Dockerfile.gpu's has not).
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_DEVICE
    value: cuda
# Where TensorRT keeps built engines and its timing cache (only read with tensorrt): an emptyDir
# (gpu.yaml) survives container restarts, so a crash-looping or OOM-killed container skips the
# engine builds. A PersistentVolumeClaim in its place keeps them across pods too (one per pod, or
# ReadWriteMany with one GPU model per node pool: engines are specific to the GPU and TensorRT
# version).
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_TRT_ENGINE_CACHE
    value: /var/cache/reward-server/tensorrt
