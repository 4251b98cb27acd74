# JSON patch (RFC 6902) of the base Deployment's env: point the server at the mounted Secrets.
# Appended (`/-`) rather than merged strategically, which would move them to the front of the
# list; the GPU component appends too, so the two stack in either order.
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
