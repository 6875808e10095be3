# A small cluster for trying prr (kind, minikube, a dev namespace): one to two serving replicas
# on half a core each, a small trainer, and an S3-compatible server in the cluster over plain
# HTTP. gRPC is plaintext here (no TLS), so the probes are kubelet's gRPC probes.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
configMapGenerator:
  - name: prrd-repository
    behavior: merge
    literals:
      - PRRD_MODELS=s3://prr-dev/models
      # An S3-compatible server in the cluster (MinIO, LocalStack, ...); http needs AWS_ALLOW_HTTP.
      - AWS_ENDPOINT_URL=http://s3.prr.svc.cluster.local:9000
      - AWS_ALLOW_HTTP=true
patches:
  - path: serve-small.yaml
  - path: train-small.yaml
  - target:
      kind: HorizontalPodAutoscaler
      name: prrd-serve
    patch: |-
      - op: replace
        path: /spec/minReplicas
        value: 1
      - op: replace
        path: /spec/maxReplicas
        value: 2
