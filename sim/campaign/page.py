"""The campaign's page and plot: ``campaign.html`` (pass rate with its Wilson interval,
the separations and waypoint misses against their limits, failures by cause, pass rate
by factor, a link to every flight's report) and ``campaign.png``."""

from __future__ import annotations

import html
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mavlink_bridge.units import FT_TO_M
from sim.campaign.stats import CAUSES

#: histogram bins per panel (enough for 1,000 flights, few enough for 10)
HIST_BINS = 40

#: marker size of the sorted per-flight plot: large for a few flights, small for many
POINT_SIZE_PT2 = (30.0, 4.0)


def _ft(rows: list[dict], key: str) -> np.ndarray:
    return np.array(
        [r[key] / FT_TO_M if isinstance(r.get(key), int | float) else np.nan for r in rows]
    )


def _histogram(ax, values: np.ndarray, passed: np.ndarray, limits, name: str) -> None:
    """A histogram of one figure per flight (ft), passed and failed stacked, its limits
    marked (``name = value ft``)."""
    fin = np.isfinite(values)
    if fin.any():
        bins = np.histogram_bin_edges(values[fin], bins=HIST_BINS)
        ax.hist(
            [values[fin & passed], values[fin & ~passed]],
            bins=bins, stacked=True, color=["tab:green", "tab:red"], label=["passed", "failed"],
        )  # fmt: skip
    for v in limits:
        ax.axvline(v, color="k", ls="--", lw=1, label=f"{name} = {v:g} ft")
    ax.set_ylabel("flights")
    if ax.get_legend_handles_labels()[0]:  # nothing to label in a campaign without figures
        ax.legend(fontsize=8)


def plot_campaign(doc: dict, path: Path) -> None:
    """The campaign figure from campaign.json content ``doc`` (results need passed,
    min_separation_m, waypoint_miss_m, separation_limit_m, waypoint_limit_m, causes):
    every flight's smallest separation (ft) with flights sorted by it, histograms of the
    separation against the required d and of the waypoint miss against its limit, and
    the failed flights per cause. No per-flight labels: it reads alike at 10 and 1,000."""
    rows = doc["results"]
    st = doc.get("statistics") or {}
    passed = np.array([bool(r.get("passed")) for r in rows], bool)
    sep, miss = _ft(rows, "min_separation_m"), _ft(rows, "waypoint_miss_m")
    d_ft = np.unique(_ft(rows, "separation_limit_m")[np.isfinite(_ft(rows, "separation_limit_m"))])
    w_ft = np.unique(_ft(rows, "waypoint_limit_m")[np.isfinite(_ft(rows, "waypoint_limit_m"))])
    fig, axs = plt.subplots(2, 2, figsize=(12, 8))
    (ax_sorted, ax_sep), (ax_miss, ax_cause) = axs
    # 1. per flight, sorted by separation: x is the flight's rank, not its name
    order = np.argsort(np.where(np.isfinite(sep), sep, np.inf), kind="stable")
    rank = np.arange(1, len(rows) + 1)
    size = POINT_SIZE_PT2[0] if len(rows) <= 100 else POINT_SIZE_PT2[1]
    for ok, colour, label in ((True, "tab:green", "passed"), (False, "tab:red", "failed")):
        sel = passed[order] == ok
        ax_sorted.scatter(rank[sel], sep[order][sel], s=size, c=colour, label=label, zorder=3)
    for d in d_ft:
        ax_sorted.axhline(d, color="k", ls="--", lw=1, label=f"required d = {d:g} ft")
    ax_sorted.set_xlabel("flights, sorted by their smallest separation")
    ax_sorted.set_ylabel("smallest separation from any obstacle (ft)")
    ax_sorted.legend(fontsize=8, loc="lower right")
    # 2. histogram of the smallest separation against d
    below = st.get("flights_below_d", 0)
    _histogram(ax_sep, sep, passed, d_ft, "d")
    ax_sep.set_title(f"smallest separation: {below} of {len(rows)} flights below d", fontsize=9)
    ax_sep.set_xlabel("smallest separation from any obstacle (ft)")
    # 3. histogram of the waypoint miss against its limit
    over = st.get("flights_over_waypoint_limit", 0)
    _histogram(ax_miss, miss, passed, w_ft, "limit")
    ax_miss.set_title(f"waypoint miss: {over} of {len(rows)} flights over the limit", fontsize=9)
    ax_miss.set_xlabel("waypoint miss (ft)")
    # 4. failures per cause (a flight may have several)
    by = st.get("failures_by_cause", {})
    names = [c for c in by if by[c]["count"]]
    counts = [by[c]["count"] for c in names]
    ax_cause.barh(range(len(names)), counts, color="tab:red")
    ax_cause.set_yticks(range(len(names)), [c.replace("_", " ") for c in names], fontsize=8)
    ax_cause.invert_yaxis()
    for i, n in enumerate(counts):
        ax_cause.text(n, i, f" {n}", va="center", fontsize=8)
    ax_cause.set_xlabel("failed flights with this cause (a flight may have several)")
    ax_cause.set_title(f"{int(np.sum(~passed))} failed flights by cause", fontsize=9)
    if not names:
        ax_cause.text(0.5, 0.5, "no failures", ha="center", transform=ax_cause.transAxes)
    for ax in axs.flat:
        ax.grid(alpha=0.3)
    lo, hi = st.get("pass_rate_interval", [math.nan, math.nan])
    lo, hi = (math.nan if v is None else v for v in (lo, hi))
    fig.suptitle(
        f"campaign: {int(passed.sum())}/{len(rows)} flights passed "
        f"({100 * passed.mean() if len(rows) else math.nan:.1f} %, "
        f"95 % Wilson interval {100 * lo:.1f}-{100 * hi:.1f} %)",
        fontsize=11,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _href(run_dir: str, base: Path) -> tuple[str, str]:
    """(link, label) of a flight's page: its report.html if drawn, else its metrics.json;
    relative to the campaign directory where it can be."""
    run = Path(run_dir)
    page = "report.html" if (run / "report.html").is_file() else "metrics.json"
    try:
        href = (run / page).relative_to(base)
    except ValueError:
        href = (run / page).resolve()
    return html.escape(str(href)), page


def write_page(doc: dict, rows: list[dict], path: Path) -> None:
    cols = list(rows[0]) if rows else []
    st = doc.get("statistics") or {}

    def cell(v) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.3f}"
        return html.escape(str(v))

    def link(res: dict) -> str:  # the flight's report if drawn, else its metrics
        href, page = _href(res["run_dir"], path.parent)
        return f"<td><a href='{href}'>{page}</a></td>"

    body = "".join(
        "<tr>" + "".join(f"<td>{cell(row[c])}</td>" for c in cols) + link(res) + "</tr>"
        for row, res in zip(rows, doc["results"], strict=True)
    )
    lo, hi = (math.nan if v is None else v for v in st.get("pass_rate_interval", [None, None]))
    sep = st.get("min_separation_m") or {}
    miss = st.get("waypoint_miss_m") or {}
    stats = (
        f"<p><b>Pass rate {doc['flights_passed']}/{doc['flights']}"
        f" = {100 * (st.get('pass_rate') or 0):.1f} %</b>, 95 % Wilson score interval "
        f"<b>{100 * lo:.1f} % – {100 * hi:.1f} %</b>. "
        f"Smallest separation: worst {sep.get('min', math.nan) / FT_TO_M:.1f} ft, "
        f"median {sep.get('median', math.nan) / FT_TO_M:.1f} ft; "
        f"{st.get('flights_below_d', 0)} flights below d. Waypoint miss: median "
        f"{miss.get('median', math.nan) / FT_TO_M:.1f} ft, worst "
        f"{miss.get('max', math.nan) / FT_TO_M:.1f} ft; "
        f"{st.get('flights_over_waypoint_limit', 0)} flights over the limit.</p>"
    )
    by_flight = {f"{r['scenario']} seed {r['seed']}": r for r in doc["results"]}
    causes = []
    for c, g in st.get("failures_by_cause", {}).items():
        links = ", ".join(
            f"<a href='{_href(by_flight[f]['run_dir'], path.parent)[0]}'>{html.escape(f)}</a>"
            if f in by_flight
            else html.escape(f)
            for f in g["flights"]
        )
        causes.append(
            f"<tr><th id='cause-{html.escape(c)}'>{html.escape(c)}</th><td>{g['count']}</td>"
            f"<td>{html.escape(g['definition'] or CAUSES.get(c, ''))}</td><td>{links}</td></tr>"
        )
    failures = (
        "<h2>Failures by cause</h2><p>Decided from each failed flight's logs by "
        "<code>sim/campaign/stats.py</code>; a flight may have several causes. Each flight "
        "links to its own report.</p><table><tr><th>cause</th><th>flights</th>"
        "<th>definition</th><th>failed flights</th></tr>" + "".join(causes) + "</table>"
        if causes
        else "<h2>Failures by cause</h2><p>No flight failed.</p>"
    )
    factors = _factor_tables(st.get("by_factor") or {})
    infra = st.get("infrastructure_failures") or {}
    if infra.get("count"):
        failures += (
            f"<h2>Infrastructure failures: {infra['count']}</h2><p>"
            f"{html.escape(infra.get('definition', ''))}</p><ul>"
            + "".join(
                f"<li>{html.escape(x['key'])} (host {html.escape(str(x['host']))}, "
                f"{x['attempts']} attempts)</li>"
                for x in infra["flights"]
            )
            + "</ul>"
        )
    verdict = "PASSED" if doc["passed"] else "FAILED"
    if not doc.get("complete", True):
        verdict = "INCOMPLETE (continue with --resume)"
    path.write_text(
        "<!doctype html><meta charset='utf-8'><title>visavoid campaign</title>"
        "<style>body{font-family:sans-serif}td,th{padding:2px 8px;border-bottom:1px solid #ddd;"
        "vertical-align:top;text-align:left}</style>"
        f"<h1>Campaign {verdict}: {doc['flights_passed']}/{doc['flights']} flights</h1>"
        f"<p><code>{html.escape(' '.join(doc['command']))}</code></p>{stats}"
        "<img src='campaign.png' alt='separation, waypoint miss and failure causes'>"
        f"{factors}{failures}<h2>Flights</h2>"
        "<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "<th>run</th></tr>"
        f"{body}</table>"
    )


#: a factor with more values than this is summarised in campaign.json only
FACTOR_TABLE_MAX_VALUES = 50


def _factor_tables(by_factor: dict) -> str:
    """The pass rate per value of each factor that has more than one value (HTML)."""
    parts = []
    for f, groups in by_factor.items():
        if len(groups) < 2:
            continue
        if len(groups) > FACTOR_TABLE_MAX_VALUES:
            parts.append(
                f"<p>{html.escape(f)}: {len(groups)} values, pass rate of each under "
                "statistics.by_factor in campaign.json</p>"
            )
            continue
        rows = "".join(
            f"<tr><td>{html.escape(v)}</td><td>{g['flights_passed']}/{g['flights']}</td>"
            f"<td>{100 * (g['pass_rate'] or 0):.1f} %</td><td>"
            + (
                f"{100 * g['pass_rate_interval'][0]:.1f}–{100 * g['pass_rate_interval'][1]:.1f} %"
                if math.isfinite(g["pass_rate_interval"][0] or math.nan)
                else "–"
            )
            + f"</td><td>{g['infrastructure_failures']}</td></tr>"
            for v, g in groups.items()
        )
        parts.append(
            f"<h3>by {html.escape(f)}</h3><table><tr><th>{html.escape(f)}</th><th>passed</th>"
            "<th>pass rate</th><th>95 % Wilson</th><th>infrastructure failures</th></tr>"
            f"{rows}</table>"
        )
    return "<h2>Pass rate by factor</h2>" + "".join(parts) if parts else ""


__all__ = ["plot_campaign", "write_page"]
