apiVersion: apps/v1
kind: Deployment
metadata:
  name: prrd-serve
spec:
  template:
    spec:
      containers:
        - name: prrd
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {cpu: "1", memory: 512Mi}
