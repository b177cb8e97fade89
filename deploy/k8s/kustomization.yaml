# kubectl apply -k deploy/k8s   (the controller ConfigMap patch is separate: see
# ingress-nginx-http-snippet.yaml)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - services.yaml
  - statefulset.yaml
  - ingress.yaml
