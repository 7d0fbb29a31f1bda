# Kugel workers: a Job of N pods (parallelism), each rendering leased tiles for the
# coordinator Service. Workers need no shared storage: the scene comes over the wire.
# A worker exits 0 when the coordinator says the job is done, so the Job completes.
apiVersion: batch/v1
kind: Job
metadata:
  name: kugel-workers
spec:
  parallelism: 4
  completions: 4
  backoffLimit: 20
  template:
    metadata:
      labels: {app: kugel, role: worker}
    spec:
      restartPolicy: OnFailure
      containers:
        - name: worker
          image: kugel:latest
          imagePullPolicy: IfNotPresent
          command: ["kugel-worker", "--connect", "kugel-coordinator:7878", "--connect-timeout", "300"]
          env:
            - name: KUGEL_TOKEN
              valueFrom:
                secretKeyRef: {name: kugel-token, key: token}
          resources:
            requests: {cpu: "4", memory: 2Gi}
            limits: {cpu: "4"}
