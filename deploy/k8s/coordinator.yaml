# The Kugel coordinator: one pod, its journal and output on a PersistentVolumeClaim, so a
# rescheduled pod resumes the render. The scene comes from the ConfigMap `kugel-scene`
# and the token from the Secret `kugel-token` (see README.md).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: kugel-journal
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 10Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: kugel-coordinator
  labels: {app: kugel, role: coordinator}
spec:
  replicas: 1
  # Never two coordinators on one journal.
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: kugel, role: coordinator}
  template:
    metadata:
      labels: {app: kugel, role: coordinator}
    spec:
      containers:
        - name: coordinator
          image: kugel:latest
          imagePullPolicy: IfNotPresent
          command: ["kugel", "serve", "/scene/scene.toml",
                    "-o", "/data/out.exr",
                    "--journal", "/data/journal",
                    "--listen", "0.0.0.0:7878",
                    "--tile-size", "32"]
          env:
            - name: KUGEL_TOKEN
              valueFrom:
                secretKeyRef: {name: kugel-token, key: token}
          ports:
            - {name: kugel, containerPort: 7878}
          volumeMounts:
            - {name: scene, mountPath: /scene, readOnly: true}
            - {name: data, mountPath: /data}
          resources:
            requests: {cpu: "1", memory: 1Gi}
      volumes:
        - name: scene
          configMap: {name: kugel-scene}
        - name: data
          persistentVolumeClaim: {claimName: kugel-journal}
---
apiVersion: v1
kind: Service
metadata:
  name: kugel-coordinator
spec:
  selector: {app: kugel, role: coordinator}
  ports:
    - {name: kugel, port: 7878, targetPort: kugel}
