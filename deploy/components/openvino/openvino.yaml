# Strategic-merge patch of the base Deployment: memory for OpenVINO and a preference for nodes
# where bf16 pays most (AMX) (the setting in env is openvino-env.yaml's). Maps merge key by key:
# resources keeps the base's CPU request and limit (REWARD_THREADS follows limits.cpu) and only
# memory changes.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: reward-server
spec:
  template:
    spec:
      # auto picks the precision on each node (openvino-env.yaml): bf16 where the CPU has it in
      # hardware, fp32 elsewhere, so any x86-64 node takes the pods and none requires a label.
      # (When bf16 was pinned, the pods had to avoid AVX-512 nodes without AMX, Skylake-SP to Ice
      # Lake, where OpenVINO emulates bf16 at about 1/30 of f32's speed; auto gives those fp32.)
      # The pods *prefer* nodes that Node Feature Discovery labels as having AMX bf16 (Sapphire
      # Rapids and later Xeons), where OpenVINO bf16 measured 3.6x the CPU provider's served
      # throughput on ViT-B/32; without NFD, or without such nodes, they schedule as the base's.
      affinity:
        nodeAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              preference:
                matchExpressions:
                  - key: feature.node.kubernetes.io/cpu-cpuid.AMXBF16
                    operator: In
                    values: ["true"]
      containers:
        - name: reward-server
          # Memory, as in the base's comment (README, "Resource bounds"), with OpenVINO's
          # M_model: the server's peak RSS on bench-models/vit-b32 with OpenVINO was 2255 MiB at
          # bf16 and 2281 MiB at f32 (release build, after 30 to 60 s of batches of 1 to 32 frames
          # and texts; 2269 MiB for the debug build; 1041 MiB on the CPU provider; 2014 MiB of
          # it already once started, when OpenVINO has compiled both towers). So 2.5 GB
          # + 3 x 128 MiB request messages + 192 MiB decoding + (256 + 2 x 32) queued tensors
          # x 0.6 MB + 64 MiB text cache + 64 MiB runtime = 3.4 GB, under a 4 Gi limit (the
          # base's 2 Gi is below the model alone). Requests equal limits (Guaranteed QoS), as in
          # the base.
          resources:
            requests:
              memory: 4Gi
            limits:
              memory: 4Gi
