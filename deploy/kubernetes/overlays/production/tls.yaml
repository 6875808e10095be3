# TLS on the gRPC port from the Secret prrd-tls; `grpc: null` removes the gRPC probe that each
# httpGet replaces (a probe has one handler).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: any
spec:
  template:
    spec:
      containers:
        - name: prrd
          env:
            - {name: PRRD_TLS_CERT, value: /etc/prrd/tls/tls.crt}
            - {name: PRRD_TLS_KEY, value: /etc/prrd/tls/tls.key}
          startupProbe:
            grpc: null
            httpGet: {path: /readyz, port: metrics}
          readinessProbe:
            grpc: null
            httpGet: {path: /readyz, port: metrics}
          livenessProbe:
            grpc: null
            httpGet: {path: /livez, port: metrics}
          volumeMounts:
            - {name: tls, mountPath: /etc/prrd/tls, readOnly: true}
      volumes:
        - name: tls
          secret:
            secretName: prrd-tls
            defaultMode: 0440
