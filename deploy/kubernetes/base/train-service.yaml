# The trainer's governing Service: its one pod is `prrd-train-0.prrd-train.prr.svc.cluster.local`,
# the address of Training (prrctl jobs ...) and of Environments.Attach for the games that train.
apiVersion: v1
kind: Service
metadata:
  name: prrd-train
  labels:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: train
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: train
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
