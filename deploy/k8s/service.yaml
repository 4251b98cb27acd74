# Headless: DNS returns one A record per ready pod, and clients balance round robin across them
# (RewardClient("dns:///reward-server.<namespace>.svc.cluster.local:50051")). A ClusterIP
# Service would pin each long-lived HTTP/2 connection, and so each client, to one pod.
apiVersion: v1
kind: Service
metadata:
  name: reward-server
  labels:
    app: reward-server
spec:
  clusterIP: None
  selector:
    app: reward-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
      protocol: TCP
