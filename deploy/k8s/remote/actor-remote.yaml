# The actors of the base, with remote inference and the thin image (no torch, no ncps; compose's
# `remote-actor`): a strategic merge patch of the container and its env entry, by name.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  template:
    spec:
      containers:
        - name: actor
          image: ncpdoom-actor:latest
          env:
            - name: NCPDOOM_INFERENCE
              value: remote
