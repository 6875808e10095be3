# A voluntary disruption (a node drain, a cluster upgrade) takes one serving replica at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: prrd-serve
  labels:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: serve
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: prrd
      app.kubernetes.io/component: serve
