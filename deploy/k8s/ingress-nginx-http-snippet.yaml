# A patch of the ingress-nginx controller's ConfigMap (not applied with the others: it belongs to
# the controller's namespace). It defines $htsched_session, the session id in the path, which
# the htsched-sessions Ingress hashes on. Apply it once per cluster:
#
#   kubectl -n ingress-nginx patch configmap ingress-nginx-controller \
#     --patch-file deploy/k8s/ingress-nginx-http-snippet.yaml
#
# (name and namespace as the controller's official manifests and Helm chart make them). Without
# it the variable is empty and every session hashes to the same pod.
data:
  http-snippet: |
    map $uri $htsched_session {
        "~^/v1/sessions/([A-Za-z0-9._-]+)(/.*)?$" $1;
        default "";
    }
