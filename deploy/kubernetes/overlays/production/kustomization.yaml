# Production: TLS on the gRPC listener of every pod, the images from the studio's registry, from
# 3 to 64 serving replicas, and a larger trainer. Kubelet's gRPC probes speak plaintext only
# (the TLS mode of Kubernetes 1.37 is not assumed), so with TLS on the probes move to prrd's
# plain-HTTP /readyz and /livez on the metrics port, which report the same states.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  # The base's names (the images that `make images` tags), pushed to the studio's registry.
  - name: prr/prrd-serve
    newName: registry.example.com/prr/prrd-serve
    newTag: 0.1.0
  - name: prr/prrd-train
    newName: registry.example.com/prr/prrd-train
    newTag: 0.1.0
configMapGenerator:
  - name: prrd-repository
    behavior: merge
    literals:
      - PRRD_MODELS=s3://studio-prr-models/production
      - AWS_REGION=eu-west-1
patches:
  # TLS and the HTTP probes, on the serving replicas and on the trainer alike.
  - path: tls.yaml
    target:
      group: apps
      version: v1
      kind: (Deployment|StatefulSet)
      labelSelector: app.kubernetes.io/name=prrd
  - path: train-large.yaml
  - target:
      kind: HorizontalPodAutoscaler
      name: prrd-serve
    # 1M unary actions/s at about 20k a 2-core replica is 50 replicas (docs/performance.md);
    # 64 leaves room for a zone's loss.
    patch: |-
      - op: replace
        path: /spec/maxReplicas
        value: 64
