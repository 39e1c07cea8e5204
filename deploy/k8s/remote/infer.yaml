# `ncpdoom infer`: answers every remote actor's observations with actions (ai/<actor>/action) and builds
# their experience. One replica: two would both answer each step.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: infer
  labels:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: infer
spec:
  replicas: 1
  strategy:
    type: Recreate # never two at once
  selector:
    matchLabels:
      app.kubernetes.io/name: ncpdoom
      app.kubernetes.io/component: infer
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ncpdoom
        app.kubernetes.io/component: infer
    spec:
      automountServiceAccountToken: false # no API access; and /run/secrets is the secrets volume
      shareProcessNamespace: true # the pause process is PID 1 and reaps, as compose's `init: true`
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: infer
          image: ncpdoom:latest
          imagePullPolicy: IfNotPresent
          args: ["infer", "--config", "/etc/ncpdoom/ncpdoom.toml"]
          env:
            - name: NCPDOOM__NET__CONNECT
              value: '["tcp/zenoh:7447"]'
            - name: NCPDOOM__NET__USER
              value: infer # answers actions on ai/*/action, builds experience for remote actors
            - name: NCPDOOM__NET__PASSWORD_FILE
              value: /run/secrets/infer-password
          volumeMounts:
            - name: config
              mountPath: /etc/ncpdoom
              readOnly: true
            - name: secrets
              mountPath: /run/secrets
              readOnly: true
          # `python -m services.health`, as compose's healthcheck (infer's default id is infer-0).
          startupProbe:
            exec:
              command: &health
                - python
                - -m
                - services.health
                - --config
                - /etc/ncpdoom/ncpdoom.toml
                - --role
                - infer
                - --id
                - infer-0
            periodSeconds: 10
            timeoutSeconds: 25
            failureThreshold: 30
          readinessProbe:
            exec:
              command: *health
            periodSeconds: 30
            timeoutSeconds: 25
            failureThreshold: 2
          livenessProbe: # 5 minutes without a session; Zenoh reconnects by itself after a router restart
            exec:
              command: *health
            periodSeconds: 60
            timeoutSeconds: 25
            failureThreshold: 5
          resources:
            requests:
              cpu: "2" # one batched forward pass for every actor's step
              memory: 1Gi
            limits:
              cpu: "4"
              memory: 2Gi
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
                  name: infer-password
                  items:
                    - key: password
                      path: infer-password
