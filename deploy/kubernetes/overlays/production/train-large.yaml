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
            - {name: PRRD_MAX_CONCURRENT_JOBS, value: "2"}
            - {name: PRRD_MAX_JOB_MEMORY_MB, value: "6144"}
          resources:
            requests: {cpu: "4", memory: 16Gi}
            limits: {cpu: "4", memory: 16Gi}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 100Gi
