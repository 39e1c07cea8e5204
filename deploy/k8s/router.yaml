# The Zenoh router (zenohd, the official image at compose's version) and its Service `zenoh`: the same
# name as the compose service, so every ncpdoom pod connects to tcp/zenoh:7447 as in docker-compose.yml.
# Its config is deploy/zenoh.json5 (a ConfigMap); its login dictionary is the Secret `zenoh-users`, made
# from `make secrets` (never in the repository), mounted where zenoh.json5 looks: /run/secrets/zenoh-users.
apiVersion: v1
kind: Service
metadata:
  name: zenoh
  labels:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: router
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: router
  ports:
    - name: zenoh # Zenoh over TCP: every client (learner, actors, monitor, watch) connects here
      port: 7447
      targetPort: zenoh
      protocol: TCP
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh
  labels:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: router
spec:
  replicas: 1 # one router: clients of two unconnected routers would not see each other
  strategy:
    type: Recreate # never two at once behind the Service
  selector:
    matchLabels:
      app.kubernetes.io/name: ncpdoom
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ncpdoom
        app.kubernetes.io/component: router
    spec:
      # No pod here talks to the Kubernetes API; the token's mount would also land inside /run/secrets
      # (the secrets volume) where /var/run is a link to /run.
      automountServiceAccountToken: false
      shareProcessNamespace: true # the pause process is PID 1 and reaps, as compose's `init: true`
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: zenoh
          image: eclipse/zenoh:1.10.2
          imagePullPolicy: IfNotPresent
          args: ["-c", "/etc/zenoh/zenoh.json5"]
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          volumeMounts:
            - name: config
              mountPath: /etc/zenoh
              readOnly: true
            - name: secrets
              mountPath: /run/secrets
              readOnly: true
          # As compose's healthcheck: the REST plugin answers a query through the router (an empty list
          # until the monitor runs), so this fails when zenohd, its plugins or its routing are down. It
          # runs inside the pod: the plugin listens on the pod's loopback only (it accepts PUT too).
          readinessProbe:
            exec:
              command: ["wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/ncpdoom/default/visualization/summary"]
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            exec:
              command: ["wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/ncpdoom/default/visualization/summary"]
            initialDelaySeconds: 10
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              cpu: "2"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
      volumes:
        - name: config
          configMap:
            name: zenoh-config
            items:
              - key: zenoh.json5
                path: zenoh.json5
        - name: secrets
          projected:
            defaultMode: 0440 # root:10001 (fsGroup), readable by the router's user only
            sources:
              - secret:
                  name: zenoh-users
                  items:
                    - key: users
                      path: zenoh-users
---
# Only Zenoh's port is open to other pods. The REST plugin, which accepts PUT and DELETE from whoever
# reaches it (weights included), listens on the pod's loopback only (deploy/zenoh.json5); this policy
# is a second wall, effective where the cluster's network plugin enforces NetworkPolicy. The probes run
# inside the pod, and `kubectl port-forward deploy/zenoh 8000` reaches the pod's loopback.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: zenoh
  labels:
    app.kubernetes.io/name: ncpdoom
    app.kubernetes.io/component: router
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: ncpdoom
      app.kubernetes.io/component: router
  policyTypes: ["Ingress"]
  ingress:
    - ports:
        - port: 7447
          protocol: TCP
