# The serving replicas: `prrd serve --role serve` (Policy, Models, health; no job store, no data
# folder) on the lean image (ONNX Runtime only). Each replica polls the repository, fetches every
# new version into its own cache folder, checks it and loads it in the background.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: prrd-serve
  labels:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: serve
spec:
  # No `replicas`: the HPA prrd-serve owns the count, and a count here would reset it at every
  # apply.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: prrd
      app.kubernetes.io/component: serve
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod must be ready (its models loaded) before an old one goes: capacity never drops.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: prrd
        app.kubernetes.io/component: serve
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # Above the preStop pause (5 s) plus prrd's --grace-period-secs (10 s), with a margin.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        fsGroup: 65532
        seccompProfile:
          type: RuntimeDefault
      # Spread the replicas over nodes, so that one node's loss takes one replica.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: prrd
              app.kubernetes.io/component: serve
      initContainers:
        # prrd refuses a token file that group or others may read; a Secret volume under fsGroup
        # is group-readable, so the tokens are copied with mode 0600 into a memory-backed folder.
        - name: tokens
          image: prrd-serve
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
          image: prrd-serve
          imagePullPolicy: IfNotPresent
          args: ["serve", "--role", "serve", "--config", "/etc/prrd/config/prrd.toml"]
          env:
            # The local mirror of the repository: each version is fetched here, checked against
            # its manifest's sha256 and served from here. It is rebuilt from the store at start.
            - {name: PRRD_MODELS_CACHE, value: /var/cache/prrd/models}
            # Scratch files, under the read-only root.
            - {name: TMPDIR, value: /var/cache/prrd}
          envFrom:
            - configMapRef: {name: prrd-repository}
            - secretRef: {name: prrd-s3-credentials}
          ports:
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: metrics, containerPort: 9090, protocol: TCP}
          # Kubelet's own gRPC probes on grpc.health.v1 (service "": the whole server). prrd
          # reports NOT_SERVING until its models are loaded and from SIGTERM on, so a replica gets
          # traffic only while it can serve it.
          startupProbe:
            grpc: {port: 50051, service: ""}
            # Up to 10 minutes for the first fetch and load of every model; liveness waits for it.
            periodSeconds: 5
            failureThreshold: 120
          readinessProbe:
            grpc: {port: 50051, service: ""}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc: {port: 50051, service: ""}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:
              # A pause before SIGTERM, while the endpoints controller and the clients' resolvers
              # drop this pod, so that new calls go to the other replicas.
              exec:
                command: ["sleep", "5"]
          # Two whole cores a replica, as measured in docs/performance.md; requests equal to the
          # limits make the pod Guaranteed (a node's static CPU manager may pin its cores). The HPA
          # scales on the CPU used against this request.
          resources:
            requests: {cpu: "2", memory: 1Gi, ephemeral-storage: 1Gi}
            limits: {cpu: "2", memory: 1Gi, ephemeral-storage: 2Gi}
          securityContext: *container-security
          volumeMounts:
            - {name: config, mountPath: /etc/prrd/config, readOnly: true}
            - {name: tokens, mountPath: /run/prrd/tokens, readOnly: true}
            - {name: cache, mountPath: /var/cache/prrd}
            # HOME, where prrd's default state folder is: writable under the read-only root, and
            # nothing in it outlives the pod (a serving replica keeps no state).
            - {name: home, mountPath: /var/lib/prrd}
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
          emptyDir: {sizeLimit: 1Gi}
        - name: home
          emptyDir: {sizeLimit: 64Mi}
