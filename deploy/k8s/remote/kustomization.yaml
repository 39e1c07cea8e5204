# The remote-inference mode as a kustomize Component, as compose's `--profile remote` (its `infer` and
# `remote-actor` services): the `infer` service (one batched model for every actor's steps, on the
# learner's latest weights), and actors that only step their games and ask it for each action.
# A Component is not applied alone; an overlay of your own takes the base and this (docs/deployment.md,
# "On a cluster"):
#   resources: [<path or URL to>/deploy/k8s]
#   components: [<path or URL to>/deploy/k8s/remote]
# (an overlay inside deploy/k8s itself would be a cycle to kustomize).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

labels:
  - pairs:
      app.kubernetes.io/part-of: ncpdoom
    includeSelectors: false
    includeTemplates: true

resources:
  - infer.yaml

patches:
  - path: actor-remote.yaml # the actors' NCPDOOM_INFERENCE becomes `remote`, their image the thin one
