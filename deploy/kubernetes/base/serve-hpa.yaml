# Scales the serving replicas on their CPU: serving is CPU-bound (ONNX Runtime inference and gRPC
# on two cores a replica), so CPU used against the 2-core request is what the load is.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: prrd-serve
  labels:
    app.kubernetes.io/name: prrd
    app.kubernetes.io/component: serve
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: prrd-serve
  # Three replicas at least: one can be rolled, one can fail, and one still serves.
  minReplicas: 3
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          # Headroom for a replica's share when another one fails or is rolled.
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - {type: Percent, value: 100, periodSeconds: 30}
    scaleDown:
      # Five minutes of lower load before a replica goes: a match-making wave is not a trend.
      stabilizationWindowSeconds: 300
      policies:
        - {type: Pods, value: 1, periodSeconds: 60}
