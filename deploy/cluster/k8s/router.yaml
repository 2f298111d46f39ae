# The zenoh router: one Deployment (a restart is survived: clients redial the Service) and the
# Service that learner and actors connect to as tcp/crowdnav-router:7447.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: crowdnav-router
  labels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: router }
spec:
  replicas: 1
  selector:
    matchLabels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: router }
  template:
    metadata:
      labels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: router }
    spec:
      containers:
        - name: router
          image: crowdnav
          args: ["router", "--config", "/etc/crowdnav/router.toml"]
          ports:
            - { name: zenoh, containerPort: 7447, protocol: TCP }
          readinessProbe:
            tcpSocket: { port: zenoh }
            periodSeconds: 5
          livenessProbe:
            tcpSocket: { port: zenoh }
            periodSeconds: 20
          resources:
            requests: { cpu: 500m, memory: 256Mi }
            limits: { memory: 1Gi }
          volumeMounts:
            - { name: config, mountPath: /etc/crowdnav, readOnly: true }
      volumes:
        - name: config
          configMap: { name: crowdnav-config }
---
apiVersion: v1
kind: Service
metadata:
  name: crowdnav-router
  labels: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: router }
spec:
  selector: { app.kubernetes.io/name: crowdnav, app.kubernetes.io/component: router }
  ports:
    - { name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP }
