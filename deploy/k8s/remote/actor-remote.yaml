# The actors of the base, with remote inference (a strategic merge patch: the env entry, by name).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  template:
    spec:
      containers:
        - name: actor
          env:
            - name: NCPDOOM_INFERENCE
              value: remote
