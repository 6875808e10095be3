# prr on Kubernetes: serving replicas (Deployment prrd-serve, lean image) that poll the model
# repository in object storage, and one trainer (StatefulSet prrd-train) that writes versions to
# it. Render with `kubectl kustomize deploy/kubernetes/overlays/dev`; docs/deployment.md explains
# each object. Overlays set the images, the bucket, the sizes and TLS.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: prr
labels:
  - pairs:
      app.kubernetes.io/part-of: prr
    includeSelectors: false
resources:
  - namespace.yaml
  - serve-deployment.yaml
  - serve-services.yaml
  - serve-hpa.yaml
  - serve-pdb.yaml
  - train-statefulset.yaml
  - train-service.yaml
# The images that `make images` builds (scripts/images.sh); an overlay points them at its registry.
images:
  - name: prrd-serve
    newName: prr/prrd-serve
    newTag: 0.1.0
  - name: prrd-train
    newName: prr/prrd-train
    newTag: 0.1.0
configMapGenerator:
  # prrd's configuration file, the same for both roles (the role is a flag of each workload).
  - name: prrd-config
    files:
      - prrd.toml=config/prrd.toml
  # The model repository: its URL (PRRD_MODELS, which beats the file's `models`) and the store's
  # settings, the standard AWS_* variables that object_store reads. An overlay merges its own.
  - name: prrd-repository
    envs:
      - config/repository.env
secretGenerator:
  # Placeholders, never real keys: each token file holds a sentence with spaces, which prrd refuses
  # at start (exit 64: "characters other than printable ASCII without spaces"), so a deployment
  # that kept them cannot run with a token anyone could read here. An overlay replaces them
  # (`behavior: replace`) with files kept out of version control; docs/deployment.md shows how.
  - name: prrd-tokens
    files:
      - admin.token=secrets/admin.token
      - policy.token=secrets/policy.token
      - env.token=secrets/env.token
  # The gRPC listener's certificate and key (PEM), mounted where an overlay turns TLS on.
  - name: prrd-tls
    type: kubernetes.io/tls
    files:
      - tls.crt=secrets/tls.crt
      - tls.key=secrets/tls.key
  # The repository's credentials, as object_store reads them (AWS_ACCESS_KEY_ID, ...).
  - name: prrd-s3-credentials
    envs:
      - secrets/s3-credentials.env
