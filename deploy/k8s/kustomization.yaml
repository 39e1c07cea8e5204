# ncpdoom on Kubernetes: the compose deployment (docker-compose.yml) as a kustomize base.
#
#   kubectl apply -k deploy/k8s           router, learner, 2 actors, monitor (docs/deployment.md, "On a cluster")
#   kubectl apply -k deploy/k8s/remote    the same with the `infer` service and thin (remote-inference) actors
#   kubectl scale deployment/actor --replicas=8
#
# Secrets are never in the repository: create them from `make secrets`' folder first (docs/deployment.md):
#   kubectl create secret generic zenoh-users --from-file=users=secrets/users
#   for r in learner actor monitor infer; do
#     kubectl create secret generic "$r-password" --from-file=password="secrets/$r.password"; done
#
# zenoh.json5 and ncpdoom.toml here are byte-for-byte copies of deploy/zenoh.json5 and deploy/ncpdoom.toml:
# kustomize loads files only from in or below this folder (its load restrictions; a symlink is refused
# too), and tests/system/test_k8s.py fails when a copy differs from its original.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

labels:
  - pairs:
      app.kubernetes.io/part-of: ncpdoom
    includeSelectors: false
    includeTemplates: true

resources:
  - router.yaml
  - learner.yaml
  - actor.yaml
  - monitor.yaml

# A changed file gives the ConfigMap a new name suffix, so the pods that mount it roll.
configMapGenerator:
  - name: zenoh-config
    files:
      - zenoh.json5
  - name: ncpdoom-config
    files:
      - ncpdoom.toml
