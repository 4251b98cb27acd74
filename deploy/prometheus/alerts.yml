# Alert rules for reward-server. Each expression is `signal > threshold`: `make test` runs every
# signal against a real Prometheus scraping a real server under load (it must return series), and
# alerts_test.yml checks with `promtool test rules` that each alert fires, and only when it should.
groups:
  - name: reward-server
    rules:
      # Server-side failures: a full queue, a stopping server, a failing model. Bad input
      # (invalid_argument) is the caller's bug and shows on the dashboard, not here.
      - alert: RewardServerHighErrorRate
        expr: |
          sum by (rpc) (rate(reward_requests_total{status=~"resource_exhausted|unavailable|internal"}[5m]))
            / sum by (rpc) (rate(reward_requests_total[5m]))
            > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          runbook_url: "docs/runbooks.md#rewardserverhigherrorrate"
          summary: "reward-server {{ $labels.rpc }}: {{ $value | humanizePercentage }} of requests fail"
          description: >-
            More than 5% of {{ $labels.rpc }} requests failed on the server side for 10 minutes
            (resource_exhausted, unavailable or internal). See the "Errors by RPC and status" panel.

      - alert: RewardServerHighLatencyP99
        expr: |
          histogram_quantile(0.99, sum by (rpc, le) (rate(reward_request_duration_seconds_bucket{status="ok"}[5m])))
            > 2.5
        for: 10m
        labels:
          severity: warning
        annotations:
          runbook_url: "docs/runbooks.md#rewardserverhighlatencyp99"
          summary: "reward-server {{ $labels.rpc }}: p99 latency {{ $value | humanizeDuration }}"
          description: >-
            The 99th percentile of successful {{ $labels.rpc }} requests stayed above 2.5 s for 10
            minutes. Compare time queued with inference time: queueing means too few replicas.

      # The batcher refuses work only when its queue is full, so refusals for 5 minutes in a row
      # mean a queue that stays full.
      - alert: RewardServerQueueFull
        expr: |
          sum by (tower) (rate(reward_queue_rejected_total[5m]))
            > 0
        for: 5m
        labels:
          severity: critical
        annotations:
          runbook_url: "docs/runbooks.md#rewardserverqueuefull"
          summary: "reward-server {{ $labels.tower }} queue is full"
          description: >-
            The {{ $labels.tower }} tower has refused jobs with RESOURCE_EXHAUSTED for 5 minutes:
            add replicas (or raise the HPA's maxReplicas) or slow the callers down.

      # A replica Prometheus cannot scrape: crashed, OOM-killed, wedged, or its metrics port
      # blocked. Probes restart a wedged pod; this says it happened.
      - alert: RewardServerTargetDown
        expr: |
          (1 - up{job="reward-server"})
            > 0
        for: 2m
        labels:
          severity: critical
        annotations:
          runbook_url: "docs/runbooks.md#rewardservertargetdown"
          summary: "reward-server target {{ $labels.instance }} is down"
          description: >-
            Prometheus has not scraped {{ $labels.instance }} for 2 minutes: the pod crashed, was
            OOM-killed, is wedged, or its metrics port is unreachable.

      # One tenant refused (over its fair share or quota, a full server, a deadline too short
      # for the queue) on more than 5% of its reward calls. Refusals carry google.rpc RetryInfo:
      # a tenant that honours it backs off; one that does not keeps being refused.
      - alert: RewardServerTenantRefused
        expr: |
          sum by (tenant) (rate(reward_tenant_refused_total[5m]))
            / sum by (tenant) (rate(reward_tenant_requests_total[5m]))
            > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          runbook_url: "docs/runbooks.md#rewardservertenantrefused"
          summary: "reward-server tenant {{ $labels.tenant }}: {{ $value | humanizePercentage }} of calls refused"
          description: >-
            More than 5% of tenant {{ $labels.tenant }}'s reward calls were refused for 10 minutes
            (over its fair share or quota, or a full server). See the "Refusals by tenant and
            reason" panel of the Tenants row.
