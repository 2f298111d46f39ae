# The learner: a StatefulSet of one, so its checkpoints live on a PersistentVolumeClaim that
# outlives the pod; a restarted pod resumes from the newest checkpoint.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: crowdnav-learner
  labels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: learner }
spec:
  replicas: 1   # exactly one learner per run
  serviceName: crowdnav-learner
  selector:
    matchLabels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: learner }
  template:
    metadata:
      labels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: learner }
    spec:
      # SIGTERM finishes the update, writes a checkpoint and stops the actors.
      terminationGracePeriodSeconds: 300
      containers:
        - name: learner
          image: crowdnav
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec crowdnav learner --config /etc/crowdnav/learner.toml --run-dir /runs/cluster
              $([ -e /runs/cluster/checkpoints/latest ] && echo --resume)
          env:
            - name: CROWDNAV_HMAC_KEY
              valueFrom: { secretKeyRef: { name: crowdnav-hmac, key: hmac.key } }
          resources:
            requests: { cpu: "4", memory: 4Gi }
            limits: { memory: 16Gi }
          volumeMounts:
            - { name: config, mountPath: /etc/crowdnav, readOnly: true }
            - { name: runs, mountPath: /runs }
      volumes:
        - name: config
          configMap: { name: crowdnav-config }
  volumeClaimTemplates:
    - metadata:
        name: runs
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: { storage: 20Gi }
---
# The StatefulSet's governing Service (headless); nothing connects to the learner directly.
apiVersion: v1
kind: Service
metadata:
  name: crowdnav-learner
  labels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: learner }
spec:
  clusterIP: None
  selector: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: learner }
