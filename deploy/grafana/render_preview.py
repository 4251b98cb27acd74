"""Draws deploy/grafana/reward-server.png, the README's picture of the dashboard, from real data.

There is no Grafana here, so this runs what the dashboard would show: a real reward-server under
a minute of changing load (1 to 6 callers and back, from two tenants; bursts that overflow a
small queue, bad input), scraped by a real Prometheus every second. It then evaluates every
panel's PromQL over the run through Prometheus' query API and plots the panels in the
dashboard's layout with matplotlib, stacking the series of stacked panels. Run by hand from
the repository root (matplotlib is a dev tool, not a test dependency):

    .venv/bin/pip install matplotlib==3.11.2
    cargo build --release --bin reward-server
    REWARD_SERVER_BIN=target/release/reward-server .venv/bin/python deploy/grafana/render_preview.py
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
from load import run_load  # noqa: E402
from stack import ALERTS, DASHBOARD, RATE_INTERVAL, Prometheus, start_server  # noqa: E402

UNITS = {"reqps": "req/s", "percentunit": "", "s": "s", "short": ""}


def callers(fraction: float) -> int:
    """1 caller, ramping to 6 at mid-run, back to 2 at the end."""
    return max(1, round(1 + 5 * math.sin(math.pi * min(fraction * 1.15, 1.0))))


def series(
    prometheus: Prometheus, expr: str, start: float, end: float
) -> list[tuple[str, list[float], list[float]]]:
    """(labels, times since start, values) of each series of a range query."""
    # Grafana fills in the rate window and the instance/pod variables ("All" is ".*").
    expr = expr.replace("$__rate_interval", RATE_INTERVAL)
    expr = expr.replace("$instance", ".*").replace("$pod", ".*")
    answer = prometheus.query_range(expr, start, end, step=1)
    if answer["status"] != "success":
        raise RuntimeError(f"{expr}: {answer.get('error')}")
    out = []
    for s in answer["data"]["result"]:
        times = [float(t) - start for t, _ in s["values"]]
        values = [float(v) for _, v in s["values"]]
        out.append((s["metric"], times, values))
    return out


def legend(template: str, labels: dict[str, str]) -> str:
    """A Grafana legendFormat filled with labels."""
    text = template
    for key, value in labels.items():
        text = text.replace("{{" + key + "}}", value)
    return text


def stack_group(panel: dict, ref_id: str) -> str | None:
    """The stack the series of target `ref_id` join, None when they are not stacked: Grafana's
    custom.stacking of the panel's defaults, or of an override matching the target's refId."""
    field = panel.get("fieldConfig", {})
    stacking = field.get("defaults", {}).get("custom", {}).get("stacking", {})
    for override in field.get("overrides", []):
        if override["matcher"] == {"id": "byFrameRefID", "options": ref_id}:
            for prop in override["properties"]:
                if prop["id"] == "custom.stacking":
                    stacking = prop["value"]
    return stacking.get("group", "A") if stacking.get("mode") == "normal" else None


def draw_timeseries(ax, panel: dict, prometheus: Prometheus, start: float, end: float) -> None:
    """One timeseries panel; stacked series are drawn as areas on top of each other."""
    unit = panel.get("fieldConfig", {}).get("defaults", {}).get("unit", "short")
    tops: dict[str, dict[float, float]] = {}
    drawn = 0
    for target in panel["targets"]:
        group = stack_group(panel, target["refId"])
        for labels, times, values in series(prometheus, target["expr"], start, end):
            if unit == "percentunit":
                values = [100 * v for v in values]
            label = legend(target["legendFormat"], labels)
            drawn += 1
            if group is None:
                ax.plot(times, values, linewidth=1.2, label=label)
                continue
            top = tops.setdefault(group, {})
            lower = [top.get(t, 0.0) for t in times]
            values = [0.0 if math.isnan(v) else v for v in values]
            upper = [lo + v for lo, v in zip(lower, values, strict=True)]
            (line,) = ax.plot(times, upper, linewidth=1.2, label=label)
            ax.fill_between(times, lower, upper, color=line.get_color(), alpha=0.3, linewidth=0)
            top.update(zip(times, upper, strict=True))
    ax.set_ylabel("%" if unit == "percentunit" else UNITS.get(unit, unit), fontsize=7)
    if drawn:
        ax.legend(fontsize=6, loc="upper left", ncol=2, frameon=False)
    else:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", alpha=0.5)


def draw_heatmap(ax, panel: dict, prometheus: Prometheus, start: float, end: float) -> None:
    """One heatmap panel (histogram buckets as rows; cumulative counts are differenced)."""
    rows = series(prometheus, panel["targets"][0]["expr"], start, end)
    rows.sort(key=lambda r: float(r[0]["le"]))
    if not rows:
        return
    length = min(len(r[2]) for r in rows)
    cumulative = [[0.0 if math.isnan(v) else v for v in r[2][:length]] for r in rows]
    cells = [cumulative[0]] + [
        [b - a for a, b in zip(lo, hi, strict=True)]
        for lo, hi in zip(cumulative, cumulative[1:], strict=False)
    ]
    ax.imshow(
        cells,
        aspect="auto",
        origin="lower",
        cmap="Oranges",
        extent=(rows[0][1][0], rows[0][1][length - 1], -0.5, len(rows) - 0.5),
    )
    ax.set_yticks(range(len(rows)), [r[0]["le"] for r in rows], fontsize=6)
    ax.set_ylabel("batch size ≤", fontsize=7)


def render(out: Path, seconds: float) -> None:
    """Runs the stack and writes the PNG."""
    dashboard = json.loads(DASHBOARD.read_text())
    server = start_server("--queue-size", "8", "--max-batch", "8")
    prometheus = Prometheus(server.metrics_url, rule_files=[ALERTS]).start()
    try:
        start = time.time()
        print(run_load(server.address, seconds, callers=callers))
        end = time.time()
        prometheus.wait_for_scrape_after(end)
        panels = [p for p in dashboard["panels"] if p["type"] != "row"]
        plt.style.use("dark_background")
        rows = {}
        for p in panels:
            rows.setdefault(p["gridPos"]["y"], []).append(p)
        fig = plt.figure(figsize=(16, 3.1 * len(rows)), facecolor="#111217")
        grid = fig.add_gridspec(len(rows), 24, hspace=0.55, wspace=2.5, top=1 - 0.35 / len(rows))
        for r, y in enumerate(sorted(rows)):
            for p in rows[y]:
                x, w = p["gridPos"]["x"], p["gridPos"]["w"]
                ax = fig.add_subplot(grid[r, x : x + w], facecolor="#181b1f")
                (draw_heatmap if p["type"] == "heatmap" else draw_timeseries)(
                    ax, p, prometheus, start, end
                )
                ax.set_title(p["title"], fontsize=9, loc="left")
                ax.tick_params(labelsize=6)
                ax.grid(alpha=0.15)
                ax.set_xlabel("seconds", fontsize=6)
        fig.suptitle(
            f"{dashboard['title']} dashboard: {seconds:.0f} s of real load on models/tiny-clip "
            f"(every panel's PromQL, evaluated by Prometheus)",
            fontsize=11,
            x=0.01,
            y=1 - 0.1 / len(rows),
            ha="left",
        )
        fig.savefig(out, dpi=80, bbox_inches="tight", facecolor=fig.get_facecolor())
        print(f"wrote {out}")
    finally:
        prometheus.stop()
        server.stop()


def main() -> None:
    """Command line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE / "reward-server.png")
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    render(args.out, args.seconds)


if __name__ == "__main__":
    main()
