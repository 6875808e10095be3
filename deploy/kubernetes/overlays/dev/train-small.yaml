apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: prrd-train
spec:
  template:
    spec:
      containers:
        - name: prrd
          env:
            # Jobs sized to the small request (the engine's estimate is checked at SubmitJob).
            - {name: PRRD_MAX_JOB_MEMORY_MB, value: "1536"}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "1", memory: 2Gi}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 5Gi
