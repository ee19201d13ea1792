# kubectl apply -k deploy/k8s   (edit config.yaml and secret.example.yaml first)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: megovista
resources:
  - namespace.yaml
  - config.yaml
  - secret.example.yaml
  - migrate-job.yaml
  - api.yaml
  - workers.yaml
  - beat.yaml
  - autoscaling.yaml
images:
  - name: megovista
    newName: registry.example.org/megovista
    newTag: "0.1.0"
