# The learner: one pod (it alone publishes weights; never scale it), its run directory (checkpoints) on a
# PersistentVolumeClaim, so a restarted or rescheduled learner resumes, as from compose's volume `run`.
apiVersion: v1
kind: Service
metadata:
  name: learner # the StatefulSet's governing Service (headless, no ports: nothing connects to the learner)
  labels:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: learner
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: learner
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: learner
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: ncpdoom
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ncpdoom
        app.kubernetes.io/component: learner
    spec:
      automountServiceAccountToken: false # no API access; and /run/secrets is the secrets volume
      shareProcessNamespace: true # the pause process is PID 1 and reaps, as compose's `init: true`
      terminationGracePeriodSeconds: 60 # SIGTERM: a last checkpoint, then its replay (docs/performance.md: seconds)
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001 # the image's `ncpdoom` user
        runAsGroup: 10001
        fsGroup: 10001 # the volume's files and the secrets are the group's
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: learner
          image: ncpdoom:latest
          imagePullPolicy: IfNotPresent
          args: ["learner", "--config", "/etc/ncpdoom/ncpdoom.toml", "--run-dir", "/var/lib/ncpdoom/run"]
          env:
            - name: NCPDOOM__NET__CONNECT
              value: '["tcp/zenoh:7447"]'
            - name: NCPDOOM__NET__USER
              value: learner # the only user the router lets publish weights (ai/**)
            - name: NCPDOOM__NET__PASSWORD_FILE
              value: /run/secrets/learner-password
          volumeMounts:
            - name: config
              mountPath: /etc/ncpdoom
              readOnly: true
            - name: run
              mountPath: /var/lib/ncpdoom/run
            - name: secrets
              mountPath: /run/secrets
              readOnly: true
          # `python -m services.health`, as compose's healthcheck: exit 0 only while the router holds the
          # learner's liveliness token (its Zenoh session is up and linked to the router) and its main loop
          # beats: a hung loop, whose Zenoh threads keep the token, sends no heartbeat within
          # monitor.stale_after_s (10 s; the check takes up to that plus --timeout's 5 s, hence 25 s). The
          # startup probe gives it time to import torch and wait for the router (net.connect_timeout_s).
          startupProbe:
            exec:
              command: &health
                - python
                - -m
                - services.health
                - --config
                - /etc/ncpdoom/ncpdoom.toml
                - --role
                - learner
                - --id
                - learner
            periodSeconds: 10
            timeoutSeconds: 25
            failureThreshold: 30
          readinessProbe:
            exec:
              command: *health
            periodSeconds: 30
            timeoutSeconds: 25
            failureThreshold: 2
          # Restart only after 5 minutes without a session or a heartbeat: Zenoh reconnects by itself when
          # the router comes back, so a short router restart must not restart the learner too.
          livenessProbe:
            exec:
              command: *health
            periodSeconds: 60
            timeoutSeconds: 25
            failureThreshold: 5
          resources:
            requests:
              cpu: "1" # learn.threads = 1 (ncpdoom.toml); raise both with NCPDOOM__LEARN__THREADS
              memory: 2Gi # the replay (replay.capacity 4000 sequences: ~0.3 GB) and torch
            limits:
              cpu: "4"
              memory: 4Gi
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
                  name: learner-password
                  items:
                    - key: password
                      path: learner-password
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
