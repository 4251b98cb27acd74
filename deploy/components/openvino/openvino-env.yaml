# JSON patch (RFC 6902) of the base Deployment's env: serve on OpenVINO with bf16 inference.
# Appended (`/-`) rather than merged strategically, which would move them to the front of the
# list (and change a running Deployment's pod template); the secure component appends too, so the
# two stack in either order.
#
# OpenVINO's CPU device, with no CPU-provider fallback: the OpenVINO image always has the
# provider, so a pod that cannot start it stops at start-up with one line saying why.
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_DEVICE
    value: openvino
# OpenVINO's INFERENCE_PRECISION_HINT (the start log says `inference=bf16`): cosine 0.99994 to
# fp32 and the same zero-shot picks on snake-clip (tests/openvino.rs).
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_OPENVINO_PRECISION
    value: bf16
