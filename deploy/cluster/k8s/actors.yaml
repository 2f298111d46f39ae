# The actors: a Deployment whose replicas must equal [run].actors in the ConfigMap (the learner
# waits for that many per update). Each pod fetches the dataset into an emptyDir first.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: crowdnav-actor
  labels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: actor }
spec:
  replicas: 4
  selector:
    matchLabels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: actor }
  template:
    metadata:
      labels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: actor }
    spec:
      initContainers:
        - name: dataset
          image: crowdnav
          args: ["data", "fetch", "--dir", "/data"]   # sha256-checked download of hbs.csv
          volumeMounts:
            - { name: data, mountPath: /data }
      containers:
        - name: actor
          image: crowdnav
          command: ["/bin/sh", "-c"]
          # Deployment pods have no ordinal: the actor id is the pod name and the index, which
          # seeds the envs and must differ between actors, is a checksum of it.
          args:
            - >-
              exec crowdnav actor --config /etc/crowdnav/actor.toml --actor-id "$POD_NAME"
              --index "$(printf %s "$POD_NAME" | cksum | cut -d' ' -f1)"
          env:
            - name: POD_NAME
              valueFrom: { fieldRef: { fieldPath: metadata.name } }
            - name: CROWDNAV_DATA_DIR
              value: /data
            - name: CROWDNAV_HMAC_KEY
              valueFrom: { secretKeyRef: { name: crowdnav-hmac, key: hmac.key } }
          resources:
            requests: { cpu: "4", memory: 2Gi }   # [actor].threads
            limits: { memory: 4Gi }
          volumeMounts:
            - { name: config, mountPath: /etc/crowdnav, readOnly: true }
            - { name: data, mountPath: /data }
      volumes:
        - name: config
          configMap: { name: crowdnav-config }
        - name: data
          emptyDir: {}
