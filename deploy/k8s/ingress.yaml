# Routing by session id with consistent hashing. Assumes the ingress-nginx controller
# (kubernetes/ingress-nginx) with class `nginx`, and its controller ConfigMap patched with
# ingress-nginx-http-snippet.yaml, which defines $htsched_session (the id in the path) at http
# level. `upstream-hash-by` makes the controller's balancer pick the pod by a consistent hash
# (ketama) of that variable over the endpoints of Service htsched.
#
# Paths are ImplementationSpecific, i.e. nginx prefix locations: `/v1/sessions/` matches
# /v1/sessions/{id} and everything under it, but not /v1/sessions itself, so
# POST /v1/sessions (the id is in the body, which cannot be hashed) and GET /v1/sessions (each
# pod lists only its own) are not routed: create with PUT /v1/sessions/{id}, list per pod
# through Service htsched-replicas. /metrics is not routed either: scrape each pod.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: htsched-sessions
  labels:
    app.kubernetes.io/name: htsched
  annotations:
    nginx.ingress.kubernetes.io/upstream-hash-by: "$htsched_session"
    # Stream NDJSON bodies and SSE answers; htsched enforces its own body limits.
    nginx.ingress.kubernetes.io/proxy-body-size: "0"
    nginx.ingress.kubernetes.io/proxy-request-buffering: "off"
    nginx.ingress.kubernetes.io/proxy-buffering: "off"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "75"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "75"
    # Never retry on another pod: it does not hold the session.
    nginx.ingress.kubernetes.io/proxy-next-upstream: "off"
spec:
  ingressClassName: nginx
  rules:
    - http:
        paths:
          - path: /v1/sessions/
            pathType: ImplementationSpecific
            backend:
              service: {name: htsched, port: {name: http}}
          - path: /healthz
            pathType: Exact
            backend:
              service: {name: htsched, port: {name: http}}
          - path: /readyz
            pathType: Exact
            backend:
              service: {name: htsched, port: {name: http}}
          - path: /v1/openapi.json
            pathType: Exact
            backend:
              service: {name: htsched, port: {name: http}}
          - path: /v1/examples
            pathType: Prefix
            backend:
              service: {name: htsched, port: {name: http}}
---
# Certificates: every request to htsched-0, whose pool runs the jobs and keeps their results.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: htsched-certificates
  labels:
    app.kubernetes.io/name: htsched
  annotations:
    nginx.ingress.kubernetes.io/proxy-body-size: "0"
    nginx.ingress.kubernetes.io/proxy-request-buffering: "off"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "75"
spec:
  ingressClassName: nginx
  rules:
    - http:
        paths:
          - path: /v1/certificates
            pathType: Prefix
            backend:
              service: {name: htsched-certificates, port: {name: http}}
