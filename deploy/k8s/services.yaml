# Three Services over the StatefulSet's pods:
#  - htsched-replicas: headless (clusterIP: None), the StatefulSet's governing Service. It gives
#    each pod a stable DNS name, htsched-N.htsched-replicas.<namespace>.svc, which Prometheus
#    scrapes and operators use for the per-replica routes (GET /v1/sessions, /metrics).
#  - htsched: what the ingress routes session requests to; ingress-nginx balances over its
#    endpoints itself (hashing the session id), so its cluster IP is not on the data path.
#  - htsched-certificates: only pod htsched-0, where every certificate job runs and is kept.
apiVersion: v1
kind: Service
metadata:
  name: htsched-replicas
  labels:
    app.kubernetes.io/name: htsched
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: htsched
  ports:
    - name: http
      port: 8080
      targetPort: http
---
apiVersion: v1
kind: Service
metadata:
  name: htsched
  labels:
    app.kubernetes.io/name: htsched
spec:
  selector:
    app.kubernetes.io/name: htsched
  ports:
    - name: http
      port: 8080
      targetPort: http
---
apiVersion: v1
kind: Service
metadata:
  name: htsched-certificates
  labels:
    app.kubernetes.io/name: htsched
spec:
  selector:
    app.kubernetes.io/name: htsched
    statefulset.kubernetes.io/pod-name: htsched-0
  ports:
    - name: http
      port: 8080
      targetPort: http
