# Two Services over the serving replicas. Clients balance themselves across the headless one's
# addresses (one DNS A record per ready pod: `dns:///prrd-serve-headless.prr.svc.cluster.local:50051`),
# which spreads every call; the ClusterIP one balances connections only (kube-proxy picks a pod
# per TCP connection, and gRPC keeps a connection for all its calls), for single-address clients
# such as grpcurl and prrctl against any replica.
apiVersion: v1
kind: Service
metadata:
  name: prrd-serve-headless
  labels:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: serve
spec:
  clusterIP: None
  # Only ready pods (models loaded) are in the DNS answer.
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: serve
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
---
apiVersion: v1
kind: Service
metadata:
  name: prrd-serve
  labels:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: serve
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: serve
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
