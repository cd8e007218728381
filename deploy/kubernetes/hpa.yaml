# Replicas follow CPU: the model is CPU-bound, and the service keeps no state between requests.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: nhuman
  labels: {app.kubernetes.io/name: nhuman}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: nhuman}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies: [{type: Percent, value: 100, periodSeconds: 30}]
    scaleDown:
      stabilizationWindowSeconds: 300
      policies: [{type: Pods, value: 1, periodSeconds: 60}]
---
# Keep at least one pod through node drains and upgrades.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: nhuman
  labels: {app.kubernetes.io/name: nhuman}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: nhuman}
