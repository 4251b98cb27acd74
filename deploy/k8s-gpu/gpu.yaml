# JSON patch (RFC 6902) of the base Deployment: one GPU, GPU nodes, CUDA, GPU-sized batches and
# memory, a startup budget for warm-up, and a folder for TensorRT's engines. Values in the base's
# env list are replaced by index; each replacement is guarded by a `test` of the variable's name,
# so a reordered base makes the patch fail instead of changing the wrong variable.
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
  path: /spec/template/spec/containers/0/env/10/name
  value: REWARD_ORT_SPINNING
- op: replace
  path: /spec/template/spec/containers/0/env/10/value
  value: "false"
# CUDA on the pod's GPU (the device plugin makes it GPU 0 inside the container), with no CPU
# fallback: a GPU pod that cannot use its GPU stops at start-up with one line saying why, and
# crash-loops visibly, instead of serving at CPU speed behind a ready probe. Set "tensorrt" for
# TensorRT in an image that has TensorRT 10 (deploy/Dockerfile.gpu's has not).
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_DEVICE
    value: cuda
# Where TensorRT keeps built engines and its timing cache (only read with tensorrt): an emptyDir
# survives container restarts, so a crash-looping or OOM-killed container skips the engine builds.
# A PersistentVolumeClaim in its place keeps them across pods too (one per pod, or ReadWriteMany
# with one GPU model per node pool: engines are specific to the GPU and TensorRT version).
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_TRT_ENGINE_CACHE
    value: /var/cache/reward-server/tensorrt
- op: add
  path: /spec/template/spec/volumes
  value:
    - name: tensorrt-cache
      emptyDir:
        sizeLimit: 4Gi
- op: add
  path: /spec/template/spec/containers/0/volumeMounts
  value:
    - name: tensorrt-cache
      mountPath: /var/cache/reward-server/tensorrt
# One whole GPU, requests equal to limits (Guaranteed QoS; an extended resource cannot be
# overcommitted anyway). Memory, as in the base's comment (README, "Resource bounds"): the host
# side of ONNX Runtime with CUDA, cuDNN and cuBLAS and ViT-B/32 fp32 is estimated at 2.5 GB (not
# measured: no GPU was at hand), + 3 x 128 MiB request messages + 192 MiB decoding
# + (512 + 2 x 128) queued tensors x 0.6 MB + 64 MiB text cache + 64 MiB runtime = 3.7 GB, under
# a 6 Gi limit that leaves room for the estimate to be off by 2.7 GB. Four cores decode and
# preprocess for the GPU (0.14 ms a 64x64 frame, 2.7 ms a 640x480 JPEG on one core).
- op: replace
  path: /spec/template/spec/containers/0/resources
  value:
    requests:
      cpu: "4"
      memory: 6Gi
      nvidia.com/gpu: 1
    limits:
      cpu: "4"
      memory: 6Gi
      nvidia.com/gpu: 1
- op: add
  path: /spec/template/spec/nodeSelector
  value:
    nvidia.com/gpu.present: "true"
- op: add
  path: /spec/template/spec/tolerations
  value:
    - key: nvidia.com/gpu
      operator: Exists
      effect: NoSchedule
# Before it listens, the server runs the vision tower once at every batch size up to --max-batch
# (1, 2, 4, ..., 128): seconds with CUDA, minutes with TensorRT building an engine for each. The
# startup probe allows 10 minutes (5 s x 120) instead of the base's 2; readiness and liveness are
# the base's, and only start once the startup probe has passed.
- op: replace
  path: /spec/template/spec/containers/0/startupProbe/periodSeconds
  value: 5
- op: replace
  path: /spec/template/spec/containers/0/startupProbe/failureThreshold
  value: 120
