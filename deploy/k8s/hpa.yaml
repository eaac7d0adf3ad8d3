# Scale the stateless replicas on CPU (needs metrics-server). Utilisation is relative to
# requests.cpu (1 core = 1 worker), so 70 % means 0.7 of a core busy per pod on average.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: riskmap
  labels:
    app.kubernetes.io/name: riskmap
    app.kubernetes.io/component: planner
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: riskmap
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp: # new pods need their warm-up before they take traffic: add them early
      stabilizationWindowSeconds: 0
      selectPolicy: Max
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Percent
          value: 50
          periodSeconds: 60
