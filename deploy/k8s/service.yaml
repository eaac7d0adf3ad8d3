# In-cluster address of the planning service: http://riskmap:8000 (POST /v1/plan).
# Replicas are stateless: plain round-robin, no session affinity. Expose it outside the
# cluster with an Ingress / Gateway or a LoadBalancer Service in front of this one.
apiVersion: v1
kind: Service
metadata:
  name: riskmap
  labels:
    app.kubernetes.io/name: riskmap
    app.kubernetes.io/component: planner
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: riskmap
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
