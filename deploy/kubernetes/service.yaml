# HTTP and gRPC in front of every ready pod. A ClusterIP balances per connection, and a
# gRPC client keeps one connection: for per-request balancing of gRPC, point clients at
# the headless `nhuman-grpc` (client-side round robin over the pod IPs) or an L7 proxy.
apiVersion: v1
kind: Service
metadata:
  name: nhuman
  labels: {app.kubernetes.io/name: nhuman}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: nhuman}
  ports:
    - {name: http, port: 8000, targetPort: http, protocol: TCP}
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: kubernetes.io/h2c}
---
apiVersion: v1
kind: Service
metadata:
  name: nhuman-grpc
  labels: {app.kubernetes.io/name: nhuman}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: nhuman}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: kubernetes.io/h2c}
