# Actors: any number of replicas (`kubectl scale deployment/actor --replicas=8`). A replica knows its pod
# name (the downward API: POD_NAME, also its hostname), which is a valid key chunk (DNS-1123: a-z 0-9 -
# .), so it is the actor's id, and its games are seeded from a hash of it, as compose seeds from the
# hostname: N replicas are N distinct actors, and a restarted container keeps its pod's id.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: ncpdoom
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ncpdoom
        app.kubernetes.io/component: actor
    spec:
      automountServiceAccountToken: false # no API access; and /run/secrets is the secrets volume
      shareProcessNamespace: true # the pause process is PID 1 and reaps the ViZDoom engines (`init: true`)
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: actor
          image: ncpdoom:latest
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c"]
          # `$$(` is a literal `$(` for the shell (Kubernetes expands `$(VAR)` in args); `$POD_NAME` is
          # the shell's.
          args:
            - >-
              exec ncpdoom actor --config /etc/ncpdoom/ncpdoom.toml --inference "$NCPDOOM_INFERENCE"
              --id "$POD_NAME" --seed "$$(printf %s "$POD_NAME" | cksum | cut -d ' ' -f 1)"
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: NCPDOOM_INFERENCE
              value: local # deploy/k8s/remote makes it `remote` (thin actors, the `infer` service)
            - name: NCPDOOM__NET__CONNECT
              value: '["tcp/zenoh:7447"]'
            - name: NCPDOOM__NET__USER
              value: actor # may write only state/** (experience, episodes, observations)
            - name: NCPDOOM__NET__PASSWORD_FILE
              value: /run/secrets/actor-password
          volumeMounts:
            - name: config
              mountPath: /etc/ncpdoom
              readOnly: true
            - name: secrets
              mountPath: /run/secrets
              readOnly: true
            - name: shm
              mountPath: /dev/shm # each ViZDoom game talks to its engine through /dev/shm
          # `python -m services.health` for this pod's own actor id (a shell, for $POD_NAME): healthy only
          # while the router holds that actor's liveliness token and its main loop beats (a heartbeat within
          # monitor.stale_after_s, 10 s: hence the 25 s timeout, with --timeout's 5 s to reach the router).
          startupProbe:
            exec:
              command: &health
                - /bin/sh
                - -c
                - >-
                  exec python -m services.health --config /etc/ncpdoom/ncpdoom.toml --role actor
                  --id "$POD_NAME"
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
              cpu: "1" # actor.envs = 8 games, each its own engine process, stepped on threads
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi # /dev/shm (at most 256Mi) counts here too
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
                  name: actor-password
                  items:
                    - key: password
                      path: actor-password
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 256Mi # compose's shm_size
