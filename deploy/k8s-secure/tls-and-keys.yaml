# JSON patch (RFC 6902) of the base Deployment: mount the Secrets, point the server at them, and
# probe over TLS with `reward-server health`.
- op: add
  path: /spec/template/spec/volumes
  value:
    - name: tls
      secret:
        secretName: reward-server-tls
        defaultMode: 0440
    - name: api-keys
      secret:
        secretName: reward-server-api-keys
        defaultMode: 0440
# The Secret files belong to group 10001, the image's user, and to nobody else.
- op: add
  path: /spec/template/spec/securityContext/fsGroup
  value: 10001
- op: add
  path: /spec/template/spec/containers/0/volumeMounts
  value:
    - name: tls
      mountPath: /etc/reward-server/tls
      readOnly: true
    - name: api-keys
      mountPath: /etc/reward-server/api-keys
      readOnly: true
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_TLS_CERT
    value: /etc/reward-server/tls/tls.crt
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_TLS_KEY
    value: /etc/reward-server/tls/tls.key
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: REWARD_API_KEY_FILE
    value: /etc/reward-server/api-keys/keys
- op: replace
  path: /spec/template/spec/containers/0/startupProbe
  value:
    exec:
      command: ["reward-server", "health", "--server", "127.0.0.1:50051", "--tls-ca", "/etc/reward-server/tls/ca.crt", "--tls-server-name", "reward-server", "--timeout", "2s"]
    periodSeconds: 2
    timeoutSeconds: 3
    failureThreshold: 60
- op: replace
  path: /spec/template/spec/containers/0/readinessProbe
  value:
    exec:
      command: ["reward-server", "health", "--server", "127.0.0.1:50051", "--tls-ca", "/etc/reward-server/tls/ca.crt", "--tls-server-name", "reward-server", "--timeout", "2s"]
    periodSeconds: 5
    timeoutSeconds: 3
    failureThreshold: 2
- op: replace
  path: /spec/template/spec/containers/0/livenessProbe
  value:
    exec:
      command: ["reward-server", "health", "--server", "127.0.0.1:50051", "--tls-ca", "/etc/reward-server/tls/ca.crt", "--tls-server-name", "reward-server", "--timeout", "4s"]
    periodSeconds: 10
    timeoutSeconds: 5
    failureThreshold: 3
