# Strategic-merge patch of the base Deployment: memory for OpenVINO and nodes where bf16 pays (AMX) or is ignored (no AVX-512)
# (the settings in env are openvino-env.yaml's). Maps merge key by key: resources keeps the base's
# CPU request and limit (REWARD_THREADS follows limits.cpu) and only memory changes.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: reward-server
spec:
  template:
    spec:
      # bf16 is not free without AMX. Not measured on such hardware; simulated on a Sapphire
      # Rapids with oneDNN capped (ONEDNN_MAX_CPU_ISA), snake-clip served at bf16 0.6-0.7x its
      # f32 throughput with AVX-512 BF16 (Cooper Lake, Zen 4), and about 1/30 of it with plain
      # AVX-512 (Skylake-SP to Ice Lake, where OpenVINO accepts the hint and emulates bf16),
      # where ViT-B/32 took 524 s to start, past the startup probe's 120 s. With AVX2 only,
      # OpenVINO ignores the hint (f32 speed). So the pods *require* a node that Node Feature
      # Discovery labels as having AMX bf16, or one without AVX-512 at all (where the hint is
      # ignored; this term also matches every node of a cluster without NFD, so such a cluster
      # still runs the pods, and the server warns at start-up when the CPU has no amx_bf16), and
      # *prefer* AMX nodes. Without NFD or AMX nodes, drop REWARD_OPENVINO_PRECISION instead
      # (OpenVINO f32: 1.1-1.2x the CPU provider here).
      affinity:
        nodeAffinity:
          requiredDuringSchedulingIgnoredDuringExecution:
            nodeSelectorTerms:
              - matchExpressions:
                  - key: feature.node.kubernetes.io/cpu-cpuid.AMXBF16
                    operator: In
                    values: ["true"]
              - matchExpressions:
                  - key: feature.node.kubernetes.io/cpu-cpuid.AVX512F
                    operator: DoesNotExist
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
