# `promtool test rules deploy/prometheus/alerts_test.yml`: each alert fires on the series it is
# meant for, after its `for`, and stays quiet on healthy or caller-error traffic.
rule_files:
  - alerts.yml
evaluation_interval: 1m
tests:
  - interval: 1m
    input_series:
      # Similarity: 6% of requests refused with a full queue.
      - series: 'reward_requests_total{rpc="Similarity",status="ok"}'
        values: '0+94x30'
      - series: 'reward_requests_total{rpc="Similarity",status="resource_exhausted"}'
        values: '0+6x30'
      # Embed: 1% internal errors, under the threshold.
      - series: 'reward_requests_total{rpc="Embed",status="ok"}'
        values: '0+99x30'
      - series: 'reward_requests_total{rpc="Embed",status="internal"}'
        values: '0+1x30'
      # Info: half the requests are bad input, which is the caller's bug, not the server's.
      - series: 'reward_requests_total{rpc="Info",status="ok"}'
        values: '0+10x30'
      - series: 'reward_requests_total{rpc="Info",status="invalid_argument"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 5m
        alertname: RewardServerHighErrorRate
        exp_alerts: []
      - eval_time: 15m
        alertname: RewardServerHighErrorRate
        exp_alerts:
          - exp_labels:
              severity: warning
              rpc: Similarity
            exp_annotations:
              runbook_url: "docs/runbooks.md#rewardserverhigherrorrate"
              summary: "reward-server Similarity: 6% of requests fail"
              description: >-
                More than 5% of Similarity requests failed on the server side for 10 minutes
                (resource_exhausted, unavailable or internal). See the "Errors by RPC and status" panel.

  - interval: 1m
    input_series:
      # Similarity: every request takes between 2.5 s and 5 s.
      - series: 'reward_request_duration_seconds_bucket{rpc="Similarity",status="ok",le="1"}'
        values: '0x30'
      - series: 'reward_request_duration_seconds_bucket{rpc="Similarity",status="ok",le="2.5"}'
        values: '0x30'
      - series: 'reward_request_duration_seconds_bucket{rpc="Similarity",status="ok",le="5"}'
        values: '0+10x30'
      - series: 'reward_request_duration_seconds_bucket{rpc="Similarity",status="ok",le="+Inf"}'
        values: '0+10x30'
      # Embed: fast.
      - series: 'reward_request_duration_seconds_bucket{rpc="Embed",status="ok",le="0.1"}'
        values: '0+10x30'
      - series: 'reward_request_duration_seconds_bucket{rpc="Embed",status="ok",le="+Inf"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 8m
        alertname: RewardServerHighLatencyP99
        exp_alerts: []
      - eval_time: 20m
        alertname: RewardServerHighLatencyP99
        exp_alerts:
          - exp_labels:
              severity: warning
              rpc: Similarity
            exp_annotations:
              runbook_url: "docs/runbooks.md#rewardserverhighlatencyp99"
              summary: "reward-server Similarity: p99 latency 4.975s"
              description: >-
                The 99th percentile of successful Similarity requests stayed above 2.5 s for 10
                minutes. Compare time queued with inference time: queueing means too few replicas.

  - interval: 1m
    input_series:
      - series: 'reward_queue_rejected_total{tower="vision"}'
        values: '0+5x30'
      - series: 'reward_queue_rejected_total{tower="text"}'
        values: '0x30'
    alert_rule_test:
      - eval_time: 3m
        alertname: RewardServerQueueFull
        exp_alerts: []
      - eval_time: 10m
        alertname: RewardServerQueueFull
        exp_alerts:
          - exp_labels:
              severity: critical
              tower: vision
            exp_annotations:
              runbook_url: "docs/runbooks.md#rewardserverqueuefull"
              summary: "reward-server vision queue is full"
              description: >-
                The vision tower has refused jobs with RESOURCE_EXHAUSTED for 5 minutes:
                add replicas (or raise the HPA's maxReplicas) or slow the callers down.

  # A target that stops answering scrapes.
  - interval: 1m
    input_series:
      - series: 'up{job="reward-server",instance="10.0.0.7:9464"}'
        values: '1 1 1 0 0 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 4m
        alertname: RewardServerTargetDown
        exp_alerts: []
      - eval_time: 6m
        alertname: RewardServerTargetDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: reward-server
              instance: 10.0.0.7:9464
            exp_annotations:
              runbook_url: "docs/runbooks.md#rewardservertargetdown"
              summary: "reward-server target 10.0.0.7:9464 is down"
              description: >-
                Prometheus has not scraped 10.0.0.7:9464 for 2 minutes: the pod crashed, was
                OOM-killed, is wedged, or its metrics port is unreachable.

  # Tenant sweep is refused on 6% of its calls (over its share, and over its quota on one of two
  # replicas); tenant eval on 4%, under the threshold.
  - interval: 1m
    input_series:
      - series: 'reward_tenant_requests_total{instance="a",tenant="sweep",rpc="Similarity",status="ok"}'
        values: '0+47x30'
      - series: 'reward_tenant_requests_total{instance="a",tenant="sweep",rpc="Similarity",status="resource_exhausted"}'
        values: '0+3x30'
      - series: 'reward_tenant_requests_total{instance="b",tenant="sweep",rpc="Similarity",status="ok"}'
        values: '0+47x30'
      - series: 'reward_tenant_requests_total{instance="b",tenant="sweep",rpc="Similarity",status="resource_exhausted"}'
        values: '0+3x30'
      - series: 'reward_tenant_refused_total{instance="a",tenant="sweep",reason="TENANT_OVER_SHARE"}'
        values: '0+3x30'
      - series: 'reward_tenant_refused_total{instance="b",tenant="sweep",reason="QUOTA_EXCEEDED"}'
        values: '0+3x30'
      - series: 'reward_tenant_requests_total{instance="a",tenant="eval",rpc="Embed",status="ok"}'
        values: '0+96x30'
      - series: 'reward_tenant_requests_total{instance="a",tenant="eval",rpc="Embed",status="resource_exhausted"}'
        values: '0+4x30'
      - series: 'reward_tenant_refused_total{instance="a",tenant="eval",reason="QUEUE_FULL"}'
        values: '0+4x30'
    alert_rule_test:
      - eval_time: 5m
        alertname: RewardServerTenantRefused
        exp_alerts: []
      - eval_time: 15m
        alertname: RewardServerTenantRefused
        exp_alerts:
          - exp_labels:
              severity: warning
              tenant: sweep
            exp_annotations:
              runbook_url: "docs/runbooks.md#rewardservertenantrefused"
              summary: "reward-server tenant sweep: 6% of calls refused"
              description: >-
                More than 5% of tenant sweep's reward calls were refused for 10 minutes
                (over its fair share or quota, or a full server). See the "Refusals by tenant and
                reason" panel of the Tenants row.

  # 4% refused, as a deadline too short and a busy server: under the threshold, never fires.
  - interval: 1m
    input_series:
      - series: 'reward_tenant_requests_total{tenant="eval",rpc="Similarity",status="ok"}'
        values: '0+96x40'
      - series: 'reward_tenant_requests_total{tenant="eval",rpc="Similarity",status="deadline_exceeded"}'
        values: '0+1x40'
      - series: 'reward_tenant_requests_total{tenant="eval",rpc="Similarity",status="resource_exhausted"}'
        values: '0+3x40'
      - series: 'reward_tenant_refused_total{tenant="eval",reason="DEADLINE_TOO_SHORT"}'
        values: '0+1x40'
      - series: 'reward_tenant_refused_total{tenant="eval",reason="SERVER_BUSY"}'
        values: '0+3x40'
    alert_rule_test:
      - eval_time: 15m
        alertname: RewardServerTenantRefused
        exp_alerts: []
      - eval_time: 40m
        alertname: RewardServerTenantRefused
        exp_alerts: []
