"""The Grafana dashboard has every panel the operators need, and is importable JSON."""

from __future__ import annotations

import json
import re

from stack import DASHBOARD, REPO, alert_rules, dashboard_queries, split_threshold

REQUIRED_PANELS = {
    "Request rate by RPC": ["reward_requests_total"],
    "Error ratio by RPC": ["reward_requests_total"],
    "Latency p50 / p95 / p99 by RPC": [
        "histogram_quantile(0.5,",
        "histogram_quantile(0.95,",
        "histogram_quantile(0.99,",
    ],
    "Queue depth, rejections and dropped jobs by tower": [
        "reward_queue_depth",
        "reward_queue_rejected_total",
    ],
    "Batch size distribution: vision tower": ["reward_batch_size_bucket"],
    "Batch size distribution: text tower": ["reward_batch_size_bucket"],
    "Time queued vs inference per tower": [
        "reward_queue_time_seconds",
        "reward_inference_duration_seconds",
    ],
    "Requests in flight and waiting for a slot": [
        "reward_requests_in_flight",
        "reward_admission_waiting",
    ],
    "Wait for a request slot p50 / p99": [
        "histogram_quantile(0.5, sum by (le) (rate(reward_admission_wait_seconds_bucket",
        "histogram_quantile(0.99, sum by (le) (rate(reward_admission_wait_seconds_bucket",
    ],
    "Text-cache hit rate": ["reward_text_cache_hits_total", "reward_text_cache_misses_total"],
    "Reward-head and learned-prompt reloads": [
        "reward_head_reloads_total",
        "reward_prompt_reloads_total",
    ],
    "Throughput by tenant": ["reward_tenant_images_total", "reward_tenant_texts_total"],
    "Share of throughput by tenant": ["reward_tenant_images_total", "group_left"],
    "Weighted fair share by tenant": ["reward_tenant_share"],
    "Queue wait p50 / p99 by tenant": [
        "histogram_quantile(0.5, sum by (tenant, le) (rate(reward_tenant_queue_wait_seconds_bucket",
        "histogram_quantile(0.99, sum by (tenant, le) (rate(reward_tenant_queue_wait_seconds_bucket",
    ],
    "Refusals by tenant and reason": ["sum by (tenant, reason) (rate(reward_tenant_refused_total"],
    "Refused share of calls by tenant": [
        "reward_tenant_refused_total",
        "reward_tenant_requests_total",
    ],
}

TENANT_SERIES = (
    "reward_tenant_requests_total",
    "reward_tenant_refused_total",
    "reward_tenant_images_total",
    "reward_tenant_texts_total",
    "reward_tenant_queue_wait_seconds_bucket",
    "reward_tenant_share",
)
"""The server's per-tenant series (label `tenant`)."""

TENANT_UNITS = {
    "Throughput by tenant": "short",
    "Share of throughput by tenant": "percentunit",
    "Weighted fair share by tenant": "percentunit",
    "Queue wait p50 / p99 by tenant": "s",
    "Refusals by tenant and reason": "reqps",
    "Refused share of calls by tenant": "percentunit",
}


def load() -> dict:
    """The dashboard JSON."""
    return json.loads(DASHBOARD.read_text())


def test_required_panels_and_their_series() -> None:
    panels = {p["title"]: p for p in load()["panels"]}
    for title, needles in REQUIRED_PANELS.items():
        assert title in panels, f"missing panel {title!r}"
        exprs = " ".join(t["expr"] for t in panels[title]["targets"])
        for needle in needles:
            assert needle in exprs, f"{title}: no {needle}"


def test_every_panel_uses_the_datasource_variable_and_has_a_place() -> None:
    dashboard = load()
    assert dashboard["uid"] == "reward-server"
    variables = {v["name"]: v for v in dashboard["templating"]["list"]}
    assert (
        variables["datasource"]["type"] == "datasource"
        and variables["datasource"]["query"] == "prometheus"
    )
    ids = [p["id"] for p in dashboard["panels"]]
    assert len(ids) == len(set(ids)), "panel ids are unique"
    for panel in dashboard["panels"]:
        grid = panel["gridPos"]
        assert 0 <= grid["x"] and grid["x"] + grid["w"] <= 24, panel["title"]
        if panel["type"] == "row":
            continue
        assert panel["datasource"]["uid"] == "${datasource}", panel["title"]
        assert panel["targets"], panel["title"]
        ref_ids = [t["refId"] for t in panel["targets"]]
        assert len(ref_ids) == len(set(ref_ids)), panel["title"]
        if panel["type"] == "heatmap":
            assert all(t.get("format") == "heatmap" for t in panel["targets"]), panel["title"]


def test_every_query_is_scoped_by_the_instance_and_pod_variables() -> None:
    dashboard = load()
    variables = {v["name"]: v for v in dashboard["templating"]["list"]}
    for name in ("instance", "pod"):
        assert variables[name]["type"] == "query" and variables[name]["includeAll"], name
        assert variables[name]["allValue"] == ".*", name
    for panel in dashboard["panels"]:
        for target in panel.get("targets", []):
            selectors = re.findall(r"\b(?:reward|process)_\w+(\{[^}]*\})?", target["expr"])
            assert selectors, (panel["title"], target["expr"])
            for labels in selectors:
                assert 'instance=~"$instance"' in labels and 'pod=~"$pod"' in labels, (
                    panel["title"],
                    target["expr"],
                )


def test_every_metric_the_server_documents_is_on_the_dashboard() -> None:
    exprs = " ".join(q.expr for q in dashboard_queries())
    # The first column of each row of docs/metrics.md's table of series.
    metrics = (REPO / "docs" / "metrics.md").read_text()
    section = metrics[metrics.index("## Series") : metrics.index("## Semantics")]
    first_cells = [line.split("|")[1] for line in section.splitlines() if line.startswith("|")]
    names = " ".join(first_cells).replace("`", " ").replace(",", " ").split()
    documented = {name for name in names if name.startswith("reward_")}
    assert documented, "docs/metrics.md's table lists the series"
    missing = sorted(n for n in documented if n not in exprs)
    assert not missing, f"documented series not on the dashboard: {missing}"


def rows(dashboard: dict) -> dict[str, list[dict]]:
    """Each row's title and the panels under it, top to bottom (Grafana's placement by gridPos)."""
    out: dict[str, list[dict]] = {}
    current = ""
    for panel in sorted(dashboard["panels"], key=lambda p: (p["gridPos"]["y"], p["gridPos"]["x"])):
        if panel["type"] == "row":
            current = panel["title"]
            out[current] = []
        else:
            out.setdefault(current, []).append(panel)
    return out


def test_tenants_row_has_every_per_tenant_series_by_tenant() -> None:
    tenants = {p["title"]: p for p in rows(load())["Tenants"]}
    assert set(tenants) == set(TENANT_UNITS), sorted(tenants)
    for title, unit in TENANT_UNITS.items():
        assert tenants[title]["fieldConfig"]["defaults"]["unit"] == unit, title
        for target in tenants[title]["targets"]:
            assert "by (tenant" in target["expr"], (title, target["expr"])
            assert "{{tenant}}" in target["legendFormat"], (title, target["legendFormat"])
    exprs = " ".join(t["expr"] for p in tenants.values() for t in p["targets"])
    missing = [name for name in TENANT_SERIES if name not in exprs]
    assert not missing, f"per-tenant series not in the Tenants row: {missing}"


def test_tenant_throughput_is_stacked_and_shares_stay_in_0_1() -> None:
    tenants = {p["title"]: p for p in rows(load())["Tenants"]}
    for title in ("Throughput by tenant", "Share of throughput by tenant"):
        custom = tenants[title]["fieldConfig"]["defaults"]["custom"]
        assert custom["stacking"]["mode"] == "normal", title
    # Images and texts are different things: each has its own stack.
    throughput = tenants["Throughput by tenant"]["fieldConfig"]
    groups = {throughput["defaults"]["custom"]["stacking"]["group"]}
    for override in throughput["overrides"]:
        assert override["matcher"]["id"] == "byFrameRefID"
        for prop in override["properties"]:
            if prop["id"] == "custom.stacking":
                groups.add(prop["value"]["group"])
    assert len(groups) == 2, groups
    for title in ("Share of throughput by tenant", "Weighted fair share by tenant"):
        defaults = tenants[title]["fieldConfig"]["defaults"]
        assert (defaults["min"], defaults["max"]) == (0, 1), title


def test_refused_share_panel_is_the_tenant_alert_signal() -> None:
    # The panel shows what RewardServerTenantRefused alerts on, over the dashboard's window.
    (rule,) = [r for r in alert_rules() if r["alert"] == "RewardServerTenantRefused"]
    signal, _ = split_threshold(rule["expr"])
    tenants = {p["title"]: p for p in rows(load())["Tenants"]}
    (target,) = tenants["Refused share of calls by tenant"]["targets"]
    unscoped = target["expr"].replace('{instance=~"$instance", pod=~"$pod"}', "")
    assert " ".join(unscoped.replace("$__rate_interval", "5m").split()) == " ".join(signal.split())
