"""The dashboard and the alert rules against reality: a real Prometheus scrapes a real
reward-server under a short load, and every PromQL expression must be valid and find series.

Needs Debian's `prometheus` package (prometheus and promtool). Outside CI a missing package skips
these tests loudly; under CI=true it fails them (.ci/run installs the package).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from load import TENANTS, run_load
from stack import (
    ALERTS,
    ALERTS_TEST,
    Prometheus,
    Query,
    alert_rules,
    dashboard_queries,
    finite_points,
    promtool,
    split_threshold,
    start_server,
)

LOAD_SECONDS = 10.0
MISSING = [b for b in ("prometheus", "promtool") if shutil.which(b) is None]


@pytest.fixture(scope="module", autouse=True)
def require_prometheus() -> None:
    """Skips (or, under CI, fails) when Debian's prometheus package is absent."""
    if not MISSING:
        return
    message = (
        f"{' and '.join(MISSING)} not installed: the dashboard and alert rules are NOT tested. "
        "Install Debian's package: apt-get install prometheus"
    )
    if os.environ.get("CI"):
        pytest.fail(f"CI: {message}")
    pytest.skip(f"!!! {message} !!!")


@dataclass(frozen=True)
class Run:
    """A Prometheus that scraped a server through a load from `start` to `end` (unix time)."""

    prometheus: Prometheus
    start: float
    end: float


@pytest.fixture(scope="module")
def run(binary: Path) -> Iterator[Run]:
    """Server + Prometheus (with the alert rules loaded) + LOAD_SECONDS of load."""
    server = start_server("--queue-size", "8", "--max-batch", "8")
    prometheus = Prometheus(server.metrics_url, rule_files=[ALERTS])
    try:
        prometheus.start()
        start = time.time()
        outcomes = run_load(server.address, LOAD_SECONDS)
        end = time.time()
        assert outcomes["similarity ok"] > 0 and outcomes["burst resource_exhausted"] > 0, outcomes
        assert all(outcomes[f"tenant {t} ok"] > 0 for t in TENANTS), outcomes
        assert prometheus.wait_for_scrape_after(end), prometheus.log()[-2000:]
        yield Run(prometheus, start, end)
    finally:
        prometheus.stop()
        server.stop()


def check_returns_series(run: Run, query: Query) -> None:
    """The expression is valid and has finite values somewhere in the load window."""
    answer = run.prometheus.query_range(query.expr, run.start, run.end + 1, step=1)
    assert answer["status"] == "success", f"{query.source}: {answer.get('error')}\n{query.expr}"
    assert answer["data"]["result"], f"{query.source} returned no series:\n{query.expr}"
    assert finite_points(answer) > 0, f"{query.source} returned only NaN/Inf:\n{query.expr}"


@pytest.mark.parametrize("query", dashboard_queries(), ids=lambda q: q.source)
def test_dashboard_expression_returns_series(run: Run, query: Query) -> None:
    check_returns_series(run, query)


@pytest.mark.parametrize("rule", alert_rules(), ids=lambda r: r["alert"])
def test_alert_signal_returns_series_and_expression_is_valid(run: Run, rule: dict) -> None:
    signal, threshold = split_threshold(rule["expr"])
    assert threshold, rule["alert"]
    check_returns_series(run, Query(f"{rule['alert']} signal", signal))
    # The whole expression (signal and threshold) parses and evaluates; healthy, it is empty.
    answer = run.prometheus.query(rule["expr"], at=run.end)
    assert answer["status"] == "success", f"{rule['alert']}: {answer.get('error')}"


def series_by(run: Run, expr: str, label: str) -> dict[str, float]:
    """`expr`'s values at the end of the load, by the value of `label`."""
    answer = run.prometheus.query(expr, at=run.end)
    assert answer["status"] == "success", f"{expr}: {answer.get('error')}"
    return {r["metric"].get(label, ""): float(r["value"][1]) for r in answer["data"]["result"]}


def test_per_tenant_series_exist_for_both_tenants(run: Run) -> None:
    # The load names two tenants in x-reward-tenant; each gets its own series, and the one whose
    # bursts were refused ("sweep") has refusals, each with its reason.
    sweep = TENANTS[0]
    requests = series_by(run, "sum by (tenant) (reward_tenant_requests_total)", "tenant")
    images = series_by(run, "sum by (tenant) (reward_tenant_images_total)", "tenant")
    for tenant in TENANTS:
        assert requests.get(tenant, 0) > 0, requests
        assert images.get(tenant, 0) > 0, images
    refused = series_by(
        run, 'sum by (tenant) (reward_tenant_requests_total{status="resource_exhausted"})', "tenant"
    )
    assert refused.get(sweep, 0) > 0, refused
    reasons = series_by(
        run, f'sum by (reason) (reward_tenant_refused_total{{tenant="{sweep}"}})', "reason"
    )
    assert reasons and all(r and r == r.upper() for r in reasons), reasons
    # Refusals are reward calls too: never more of them than calls.
    assert sum(reasons.values()) <= requests[sweep], (reasons, requests)
    # sweep's Embed calls send texts; both tenants' images wait in the vision queue.
    texts = series_by(run, "sum by (tenant) (reward_tenant_texts_total)", "tenant")
    assert texts.get(sweep, 0) > 0, texts
    waits = series_by(run, "sum by (tenant) (reward_tenant_queue_wait_seconds_count)", "tenant")
    assert all(waits.get(t, 0) > 0 for t in TENANTS), waits
    shares = series_by(run, "max by (tenant) (reward_tenant_share)", "tenant")
    assert shares and all(0 <= v <= 1 for v in shares.values()), shares


def test_rules_load_and_evaluate_in_prometheus(run: Run) -> None:
    groups = run.prometheus.api("rules")["data"]["groups"]
    rules = [r for g in groups for r in g["rules"]]
    assert sorted(r["name"] for r in rules) == sorted(r["alert"] for r in alert_rules())
    for r in rules:
        assert r["health"] == "ok", f"{r['name']}: {r.get('lastError')}"
        assert r["lastEvaluation"] and not r["lastEvaluation"].startswith("0001"), r["name"]


def test_queue_full_alert_goes_pending_under_the_burst_load(run: Run) -> None:
    # The load's bursts really fill the queue, so the real rule starts its `for` clock.
    alerts = run.prometheus.api("alerts")["data"]["alerts"]
    names = {a["labels"]["alertname"] for a in alerts}
    assert "RewardServerQueueFull" in names, alerts


def test_promtool_check_rules() -> None:
    result = promtool("check", "rules", str(ALERTS))
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"SUCCESS: {len(alert_rules())} rules found" in result.stdout


def test_promtool_unit_tests_fire_each_alert() -> None:
    result = promtool("test", "rules", str(ALERTS_TEST))
    assert result.returncode == 0, result.stdout + result.stderr
    cases = yaml.safe_load(ALERTS_TEST.read_text())["tests"]
    tested = {check["alertname"] for case in cases for check in case["alert_rule_test"]}
    assert tested == {r["alert"] for r in alert_rules()}, "every alert has a unit test"
