"""The Grafana dashboard has every panel the operators need, and is importable JSON."""

from __future__ import annotations

import json
import re

from stack import DASHBOARD, REPO, dashboard_queries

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
    "Requests in flight": ["reward_requests_in_flight"],
    "Text-cache hit rate": ["reward_text_cache_hits_total", "reward_text_cache_misses_total"],
    "Reward-head and learned-prompt reloads": [
        "reward_head_reloads_total",
        "reward_prompt_reloads_total",
    ],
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
    readme = (REPO / "README.md").read_text()
    table = readme[readme.index("## Metrics") : readme.index("## Performance")]
    documented = {name for name in table.replace("`", " ").split() if name.startswith("reward_")}
    assert documented, "the README's metrics table lists the series"
    missing = sorted(n for n in documented if n not in exprs)
    assert not missing, f"documented series not on the dashboard: {missing}"
