"""The flight report's HTML page: verdict, pass criteria, timeline, metrics and figures.

Metrics are shown in SI (with the ft copies the metrics carry); the figures are listed as
(file under ``figures/``, label "Fig. N", caption).
"""

from __future__ import annotations

import html
import json
import math

from mavlink_bridge.units import M_TO_FT
from sim.scenarios.scenario import Scenario

M2FT = M_TO_FT


def _fmt(v) -> str:
    if isinstance(v, float):
        return "—" if not math.isfinite(v) else f"{v:.3f}"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items())
    return html.escape(str(v))


def _timeline(scenario: Scenario, metrics: dict) -> str:
    """The paper's Sec. VI.C narrative for this flight: start, passes, waypoint, stop."""
    parts = ["start at X0: t = 0.0 s"]
    for ob, tc, sep in zip(
        scenario.obstacles,
        metrics.get("closest_approach_time_s", []),
        metrics.get("min_separation_m", []),
        strict=False,
    ):
        parts.append(
            f"passed {html.escape(ob.name)} at t = {tc:.1f} s, {sep * M2FT:.1f} ft from its centre"
        )
    for tw in metrics.get("waypoint_time_s", []):
        if tw is not None and math.isfinite(tw):
            parts.append(f"reached the waypoint at t = {tw:.1f} s")
    dur = metrics.get("sim_duration_s")
    if dur:
        err = metrics.get("final_position_error_m")
        errs = f", {err * M2FT:.1f} ft from the final point" if err is not None else ""
        parts.append(f"stopped and handed back by t = {dur:.1f} s{errs}")
    return "; ".join(parts) + "."


def page_html(scenario: Scenario, metrics: dict, figs: list[tuple[str, str, str]]) -> str:
    """The report page (a complete HTML document) for one flight's metrics and figures."""
    ok = metrics.get("passed")
    rows = []
    for name, c in metrics.get("criteria", {}).items():
        rows.append(
            f"<tr><td>{html.escape(name)}</td><td>{_fmt(c['value'])}</td>"
            f"<td>{_fmt(c['limit'])}</td><td class={'ok' if c['ok'] else 'bad'}>"
            f"{'pass' if c['ok'] else 'FAIL'}</td></tr>"
        )
    keys = (
        "min_separation_m",
        "min_separation_ft",
        "waypoint_miss_m",
        "waypoint_miss_ft",
        "final_position_error_m",
        "final_position_error_ft",
        "estimation_error_at_closest_m",
        "estimation_error_at_closest_ft",
        "velocity_error_at_closest_m_s",
        "velocity_error_at_closest_ft_s",
        "association_errors",
        "false_measurements",
        "duplicate_tracks",
        "realtime_factor",
        "companion_latency_ms",
        "sim_duration_s",
        "seed",
    )
    mrows = "".join(
        f"<tr><td>{k}</td><td>{_fmt(metrics[k])}</td></tr>" for k in keys if k in metrics
    )
    body = "".join(
        f'<figure><img src="figures/{f}" alt="{html.escape(n)}"><figcaption><b>{html.escape(n)}'
        f"</b> {html.escape(cap)}</figcaption></figure>"
        for f, n, cap in figs
    )
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>visavoid flight: {html.escape(scenario.name)}</title>
<style>body{{font-family:sans-serif;max-width:980px;margin:auto;padding:1em}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:3px 8px}}
.ok{{color:#070}}.bad{{color:#b00;font-weight:bold}}img{{max-width:100%}}
figure{{margin:1.5em 0}}</style></head><body>
<h1>Flight <code>{html.escape(scenario.name)}</code>:
<span class={"ok" if ok else "bad"}>{"PASSED" if ok else "FAILED"}</span></h1>
<p>{html.escape(scenario.description)}</p>
<h2>Pass criteria (SI)</h2>
<table><tr><th>criterion</th><th>value</th><th>limit</th><th></th></tr>{"".join(rows)}</table>
<h2>Timeline (vehicle clock)</h2><p>{_timeline(scenario, metrics)}</p>
<h2>Metrics</h2><table>{mrows}</table>
<p>All metrics with units: <a href="metrics.json">metrics.json</a>. Logs:
<code>truth.csv</code>, <code>camera_truth.csv</code>, <code>companion/*.csv</code>,
<code>flight.tlog</code>.</p>
<h2>Figures (the paper's Figs. 6–15, from this flight)</h2>{body}
<pre>{html.escape(json.dumps(metrics.get("versions", {})))}</pre>
</body></html>
"""
