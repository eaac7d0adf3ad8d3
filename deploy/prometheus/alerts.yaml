# Prometheus alerting rules of the RiskMap planning service (docs/deploy.md, "Dashboard and alerts").
# Load with `rule_files: [alerts.yaml]` in prometheus.yml; every expression names only series that
# the service's /metrics exports (tests/deploy/test_deploy_observability.py checks it).
# The rates are over all scraped workers; add `by (instance)` to page per pod.
groups:
  - name: riskmap
    rules:
      - alert: RiskmapServerErrors
        # 5xx answers other than load shedding (503 has its own alert): bugs, not load
        expr: |
          sum(rate(riskmap_plan_requests_total{code=~"5..", code!="503"}[5m]))
            / clamp_min(sum(rate(riskmap_plan_requests_total[5m])), 1e-9) > 0.01
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "RiskMap: {{ $value | humanizePercentage }} of plan requests end in a 5xx"
          description: >-
            More than 1 % of /v1/plan answers were 500s (other than 503 shedding) for 5 minutes.
            The service logs the traceback of each; the request was dropped, the worker serves on.

      - alert: RiskmapOverBudget
        expr: |
          sum(rate(riskmap_plan_over_budget_total[5m]))
            / clamp_min(sum(rate(riskmap_plan_status_total[5m])), 1e-9) > 0.05
        for: 10m
        labels:
          severity: warn
        annotations:
          summary: "RiskMap: {{ $value | humanizePercentage }} of plans overran their real-time budget"
          description: >-
            More than 5 % of plans took longer than their budget (RISKMAP_BUDGET_MS or the
            request's deadline_ms) for 10 minutes, even after lowering the sample density. The
            workers are short of CPU: scale out or lower RISKMAP_CONCURRENCY_LIMIT.

      - alert: RiskmapShedding
        expr: |
          sum(rate(riskmap_plan_shed_total[5m]))
            / clamp_min(sum(rate(riskmap_plan_requests_total[5m])), 1e-9) > 0.02
        for: 5m
        labels:
          severity: warn
        annotations:
          summary: "RiskMap sheds {{ $value | humanizePercentage }} of plan requests with 503"
          description: >-
            More than 2 % of plan requests were refused with 503 + Retry-After because a worker
            had RISKMAP_CONCURRENCY_LIMIT plans in flight. Add replicas (the HPA may be at its
            maximum) or check for a client that does not back off.

      - alert: RiskmapNotReady
        expr: riskmap_ready == 0
        for: 2m
        labels:
          severity: page
        annotations:
          summary: "RiskMap worker {{ $labels.instance }} is not ready"
          description: >-
            /readyz has said 503 for 2 minutes: the model is not loaded or its warm-up failed
            (GET /readyz says which). New pods warm up in seconds, so this is not a rollout.

      - alert: RiskmapAbsent
        expr: absent(riskmap_ready)
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "No RiskMap worker is scraped"
          description: >-
            Prometheus has no riskmap_ready series: every pod is down or the scrape
            configuration (prometheus.io/scrape annotations in deploy/k8s) lost them.
