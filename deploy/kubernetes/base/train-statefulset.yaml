# The trainer: `prrd serve --role train` (Training and Environments) on the trainer image
# (libtorch and MuJoCo). It runs the jobs of its data folder, a volume of its own that keeps the
# job store and checkpoints across restarts, and publishes each finished version to the
# repository, from which the serving replicas load it.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: prrd-train
  labels:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: train
spec:
  # Exactly one: one daemon owns a data folder (a second one exits 64), and the job store is its.
  replicas: 1
  serviceName: prrd-train
  podManagementPolicy: OrderedReady
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels:
      app.kubernetes.io/name: prrd
      app.kubernetes.io/component: train
  template:
    metadata:
      labels:
        app.kubernetes.io/name: prrd
        app.kubernetes.io/component: train
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM checkpoints the running jobs (they resume at the next start): above prrd's
      # --grace-period-secs (10 s) plus the time to write a checkpoint.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        fsGroup: 65532
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      initContainers:
        # As in prrd-serve: the tokens with mode 0600, which prrd requires.
        - name: tokens
          image: prrd-train
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c", "install -m 0600 /etc/prrd/tokens-secret/*.token /run/prrd/tokens/"]
          resources:
            requests: {cpu: 10m, memory: 16Mi}
            limits: {cpu: 100m, memory: 32Mi}
          securityContext: &container-security
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - {name: tokens-secret, mountPath: /etc/prrd/tokens-secret, readOnly: true}
            - {name: tokens, mountPath: /run/prrd/tokens}
      containers:
        - name: prrd
          image: prrd-train
          imagePullPolicy: IfNotPresent
          args: ["serve", "--role", "train", "--config", "/etc/prrd/config/prrd.toml", "--data-dir", "/var/lib/prrd"]
          env:
            # The trainer sweeps the repository at start and then this often: version folders that
            # never got their manifest (an upload a kill interrupted), older than this, go.
            - {name: PRRD_REPOSITORY_SWEEP_AFTER, value: 1h}
            - {name: TMPDIR, value: /var/cache/prrd}
          envFrom:
            - configMapRef: {name: prrd-repository}
            - secretRef: {name: prrd-s3-credentials}
          ports:
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: metrics, containerPort: 9090, protocol: TCP}
          startupProbe:
            grpc: {port: 50051, service: ""}
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc: {port: 50051, service: ""}
            periodSeconds: 10
            timeoutSeconds: 2
          livenessProbe:
            grpc: {port: 50051, service: ""}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          # --max-job-memory-mb is 4096 by default: a job's estimate fits the request, with room
          # for libtorch and the daemon.
          resources:
            requests: {cpu: "2", memory: 6Gi, ephemeral-storage: 1Gi}
            limits: {cpu: "2", memory: 6Gi, ephemeral-storage: 4Gi}
          securityContext: *container-security
          volumeMounts:
            - {name: config, mountPath: /etc/prrd/config, readOnly: true}
            - {name: tokens, mountPath: /run/prrd/tokens, readOnly: true}
            - {name: data, mountPath: /var/lib/prrd}
            - {name: cache, mountPath: /var/cache/prrd}
      volumes:
        - name: config
          configMap:
            name: prrd-config
        - name: tokens-secret
          secret:
            secretName: prrd-tokens
            defaultMode: 0440
        - name: tokens
          emptyDir: {medium: Memory, sizeLimit: 1Mi}
        - name: cache
          emptyDir: {sizeLimit: 2Gi}
  # The data folder: the job store, checkpoints and the admin state, kept across restarts.
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
