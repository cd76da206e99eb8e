# hint-server on Kubernetes: three stateless replicas behind a headless Service (each robot's
# hint-client resolves the name to every pod and balances over them itself, with health watches
# and failover; see clients/rust), native gRPC probes on the plaintext health-only port.
#
#   kubectl create secret generic hint-secrets \
#     --from-file=server.pem=certs/server.pem --from-file=server-key.pem=certs/server-key.pem \
#     --from-file=tokens.toml=tokens.toml
#   kubectl apply -f deploy/kubernetes.yaml
#
# The server certificate must name the Service (hint-server certs --host
# hint-server.default.svc.cluster.local --host hint-server ...).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: hint-server
  labels: { app: hint-server }
spec:
  replicas: 3
  selector:
    matchLabels: { app: hint-server }
  strategy:
    rollingUpdate: { maxUnavailable: 1, maxSurge: 1 }
  template:
    metadata:
      labels: { app: hint-server }
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: hint-server
          image: hint-server:latest
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: health, containerPort: 50052 }
            # Internal only: /metrics names identities (hint_requests_total{identity}). Bound
            # to the pod's address for the scraper; not in the public Service below.
            - { name: metrics, containerPort: 9100 }
          readinessProbe:
            grpc: { port: 50052, service: hint.planner.v1.Planner }
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc: { port: 50052 }
            initialDelaySeconds: 10
            periodSeconds: 10
          resources:
            requests: { cpu: "2", memory: 1Gi }
            limits: { memory: 2Gi }
          volumeMounts:
            - { name: secrets, mountPath: /etc/hint, readOnly: true }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
      volumes:
        - name: secrets
          secret: { secretName: hint-secrets }
---
apiVersion: v1
kind: Service
metadata:
  name: hint-server
  labels: { app: hint-server }
spec:
  clusterIP: None
  selector: { app: hint-server }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc }
---
# Metrics for the cluster's Prometheus only: a Service of its own (scrape it by this name or by
# pod), and a NetworkPolicy that lets nothing but the monitoring namespace reach port 9100
# (gRPC on 50051 and health on 50052 stay open to the robots and the kubelet).
apiVersion: v1
kind: Service
metadata:
  name: hint-server-metrics
  labels: { app: hint-server, role: metrics }
spec:
  clusterIP: None
  selector: { app: hint-server }
  ports:
    - { name: metrics, port: 9100, targetPort: metrics }
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: hint-server-metrics
spec:
  podSelector:
    matchLabels: { app: hint-server }
  policyTypes: [Ingress]
  ingress:
    - ports:
        - { port: 50051, protocol: TCP }
        - { port: 50052, protocol: TCP }
    - from:
        - namespaceSelector:
            matchLabels: { kubernetes.io/metadata.name: monitoring }
      ports:
        - { port: 9100, protocol: TCP }
