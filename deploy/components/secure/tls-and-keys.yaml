# Strategic-merge patch of the base Deployment: mount the Secrets and probe over TLS with
# `reward-server health` (the flags pointing the server at the Secrets are tls-and-keys-env.yaml's).
# Volumes merge with the Deployment's by name and volumeMounts by mountPath, so the GPU
# component's engine cache is kept, whichever is applied first.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: reward-server
spec:
  template:
    spec:
      # The Secret files belong to group 10001, the image's user, and to nobody else.
      securityContext:
        fsGroup: 10001
      containers:
        - name: reward-server
          volumeMounts:
            - name: tls
              mountPath: /etc/reward-server/tls
              readOnly: true
            - name: api-keys
              mountPath: /etc/reward-server/api-keys
              readOnly: true
          # Kubernetes' built-in gRPC probe cannot speak TLS: each probe's handler becomes an exec
          # of the binary's own health check (`grpc: null` removes the base's), with a timeout
          # above the command's own --timeout. Only the handler and the timeout are set here: how
          # often and how long each probe tries (periodSeconds, failureThreshold) stay the base's,
          # or another component's, such as the GPU's ten-minute startup budget.
          startupProbe:
            grpc: null
            exec:
              command: ["reward-server", "health", "--server", "127.0.0.1:50051", "--tls-ca", "/etc/reward-server/tls/ca.crt", "--tls-server-name", "reward-server", "--timeout", "2s"]
            timeoutSeconds: 3
          readinessProbe:
            grpc: null
            exec:
              command: ["reward-server", "health", "--server", "127.0.0.1:50051", "--tls-ca", "/etc/reward-server/tls/ca.crt", "--tls-server-name", "reward-server", "--timeout", "2s"]
            timeoutSeconds: 3
          livenessProbe:
            grpc: null
            exec:
              command: ["reward-server", "health", "--server", "127.0.0.1:50051", "--tls-ca", "/etc/reward-server/tls/ca.crt", "--tls-server-name", "reward-server", "--timeout", "4s"]
            timeoutSeconds: 5
      volumes:
        - name: tls
          secret:
            secretName: reward-server-tls
            defaultMode: 0440
        - name: api-keys
          secret:
            secretName: reward-server-api-keys
            defaultMode: 0440
