# Strategic-merge patch of the base Deployment: one GPU, GPU nodes, memory for CUDA, a startup
# budget for warm-up, and a folder for TensorRT's engines (the settings in env are gpu-env.yaml's).
# Lists merge with the Deployment's by key (containers and volumes by name, volumeMounts by
# mountPath), so the secure component's volumes and mounts are kept, whichever is applied first.
# Maps merge key by key: the startup probe gets this budget and keeps its handler.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: reward-server
spec:
  template:
    spec:
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: reward-server
          volumeMounts:
            - name: tensorrt-cache
              mountPath: /var/cache/reward-server/tensorrt
          # One whole GPU, requests equal to limits (Guaranteed QoS; an extended resource cannot
          # be overcommitted anyway). Memory, as in the base's comment (README, "Resource
          # bounds"): the host side of ONNX Runtime with CUDA, cuDNN and cuBLAS and ViT-B/32 fp32
          # is estimated at 2.5 GB (not measured: no GPU was at hand), + 3 x 128 MiB request
          # messages + 192 MiB decoding + (512 + 2 x 128) queued tensors x 0.6 MB + 64 MiB text
          # cache + 64 MiB runtime = 3.7 GB, under a 6 Gi limit that leaves room for the estimate
          # to be off by 2.7 GB. Four cores decode and preprocess for the GPU (0.14 ms a 64x64
          # frame, 2.7 ms a 640x480 JPEG on one core).
          resources:
            requests:
              cpu: "4"
              memory: 6Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 6Gi
              nvidia.com/gpu: 1
          # Before it listens, the server runs the vision tower once at every batch size up to
          # --max-batch (1, 2, 4, ..., 128): seconds with CUDA, minutes with TensorRT building an
          # engine for each. The startup probe allows 10 minutes (5 s x 120) instead of the base's
          # 2. Only the budget is set here, not how the probe asks: the base's gRPC probe, or the
          # secure component's TLS exec probe, keeps its handler and timeout. Readiness and
          # liveness are left alone, and only start once the startup probe has passed.
          startupProbe:
            periodSeconds: 5
            failureThreshold: 120
      volumes:
        - name: tensorrt-cache
          emptyDir:
            sizeLimit: 4Gi
