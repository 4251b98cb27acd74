# reward-server on Kubernetes: `kubectl apply -k deploy/k8s` (set the image with `kustomize edit set image`).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: reward-server
      app.kubernetes.io/part-of: reward-server
    includeSelectors: false
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - networkpolicy.yaml
  - serviceaccount.yaml
images:
  # A pinned tag (the crate's version), never `latest`: a rollout must say what it runs.
  - name: reward-server
    newTag: 0.1.0
