# The monitor: the summary, episodes.csv and TensorBoard scalars in its own run directory (a
# PersistentVolumeClaim, so a restarted monitor resumes its counts), and the live dashboard on the
# Service `monitor`, port 8080 (`kubectl port-forward svc/monitor 8080`).
apiVersion: v1
kind: Service
metadata:
  name: monitor
  labels:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: monitor
  annotations: # Prometheus's kubernetes-service-endpoints discovery scrapes /metrics (docs/dashboard.md)
    prometheus.io/scrape: "true"
    prometheus.io/port: "8080"
    prometheus.io/path: /metrics
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: monitor
  ports:
    - name: http # the live dashboard (read-only)
      port: 8080
      targetPort: http
      protocol: TCP
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: monitor
  labels:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: monitor
spec:
  serviceName: monitor
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: ncpdoom
      app.kubernetes.io/component: monitor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ncpdoom
        app.kubernetes.io/component: monitor
    spec:
      automountServiceAccountToken: false # no API access; and /run/secrets is the secrets volume
      shareProcessNamespace: true # the pause process is PID 1 and reaps, as compose's `init: true`
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: monitor
          image: ncpdoom:latest
          imagePullPolicy: IfNotPresent
          args: ["monitor", "--config", "/etc/ncpdoom/ncpdoom.toml", "--run-dir", "/var/lib/ncpdoom/run"]
          env:
            - name: NCPDOOM__NET__CONNECT
              value: '["tcp/zenoh:7447"]'
            - name: NCPDOOM__MONITOR__HTTP_HOST
              value: 0.0.0.0 # the live dashboard, on the pod's address
            - name: NCPDOOM__NET__USER
              value: monitor # may write only visualization/** (the summary)
            - name: NCPDOOM__NET__PASSWORD_FILE
              value: /run/secrets/monitor-password
          ports:
            - name: http
              containerPort: 8080 # monitor.http_port
              protocol: TCP
          volumeMounts:
            - name: config
              mountPath: /etc/ncpdoom
              readOnly: true
            - name: run
              mountPath: /var/lib/ncpdoom/run
            - name: secrets
              mountPath: /run/secrets
              readOnly: true
          # Started and alive: `python -m services.health`, as compose's healthcheck (its id is the default
          # HOST-PID, the host being the pod name). Ready: the dashboard's /healthz answers ok while the
          # main loop publishes summaries (503 after monitor.stale_after_s without one), so the Service sends
          # viewers to it even while the router is away (the dashboard then says so), not while it hangs.
          startupProbe:
            exec:
              command: &health
                - python
                - -m
                - services.health
                - --config
                - /etc/ncpdoom/ncpdoom.toml
                - --role
                - monitor
                - --this-host
            periodSeconds: 10
            timeoutSeconds: 25
            failureThreshold: 30
          readinessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe: # 5 minutes without a session; Zenoh reconnects by itself after a router restart
            exec:
              command: *health
            periodSeconds: 60
            timeoutSeconds: 25
            failureThreshold: 5
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
      volumes:
        - name: config
          configMap:
            name: ncpdoom-config
            items:
              - key: ncpdoom.toml
                path: ncpdoom.toml
        - name: secrets
          projected:
            defaultMode: 0440
            sources:
              - secret:
                  name: monitor-password
                  items:
                    - key: password
                      path: monitor-password
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
