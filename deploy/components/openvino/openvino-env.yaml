# JSON patch (RFC 6902) of the base Deployment's env: serve with --device auto, which finds
# OpenVINO in this component's image. Appended (`/-`) rather than merged strategically, which would
# move it to the front of the list (and change a running Deployment's pod template); the secure
# component appends too, so the two stack in either order.
#
# auto is the server's default; it is set here to say so in the manifest (and so that nothing
# else's REWARD_DEVICE applies). With the onnxruntime-openvino library on x86-64, auto serves on
# OpenVINO's CPU device in bf16 where the CPU has bf16 in hardware (AMX or AVX-512 BF16: the start
# log says `inference=bf16`), else in fp32, so no REWARD_OPENVINO_PRECISION is set: a CPU without
# hardware bf16 (where OpenVINO would emulate it, at about 1/30 of fp32's speed) never gets it.
# Where OpenVINO cannot start, or its output fails the start-up check against the CPU provider
# (--min-fidelity, default 0.999), the pod serves on the CPU provider of the same library, on the
# same cores and memory, with a warning in the log and Info.device_reason saying why: slower
# (OpenVINO measured 1.3x to 3.7x the CPU provider, docs/execution-providers.md), not wrong, and
# the pod still starts and serves, as a CPU pod should. To pin the path
# instead (stop at start-up rather than fall back), set REWARD_DEVICE to openvino, and
# REWARD_OPENVINO_PRECISION to bf16 or fp32.
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_DEVICE
    value: auto
