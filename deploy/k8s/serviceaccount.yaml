# The server's own identity, with no API token: it never talks to the Kubernetes API.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: reward-server
automountServiceAccountToken: false
