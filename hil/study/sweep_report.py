"""The report of ``hil sweep --report DIR``: the JSON, one PNG per group, and an index.html.

Each group's figure plots every controller's Es against the swept variable
(the grid's one varying key, else the scenario's index), on a log scale, with
every unstable or failed run marked by a red cross.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from hil.study import targets
from hil.study.sweep import verdict

MARKERS = {"pid": "o", "adaptive": "s", "rs": "^", "impid": "v"}


def _axis(scenarios: list[dict[str, Any]]) -> tuple[str, list[float] | None]:
    """The one spec key that varies within a group and is a number, if there is one."""
    keys = ("ts_s", "noise_deg", "delay_s", "duration_s")
    for key in keys:
        vals = [sc["spec"][key] for sc in scenarios]
        if len(set(vals)) > 1:
            return key, [float(v) for v in vals]
    tone_hz = [sc["spec"]["tones"][0]["hz"] if sc["spec"]["tones"] else None for sc in scenarios]
    if None not in tone_hz and len(set(tone_hz)) > 1:
        return "tone (Hz)", [float(v) for v in tone_hz]  # type: ignore[arg-type]
    return "scenario", None


def plot_group(path: Path, group: str, scenarios: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    label, xs = _axis(scenarios)
    x = np.asarray(xs if xs is not None else range(len(scenarios)), dtype=float)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    kinds = sorted({k for sc in scenarios for k in sc["results"]}, key=list(MARKERS).index)
    for kind in kinds:
        es, bad_x, bad_y = [], [], []
        for xi, sc in zip(x, scenarios, strict=True):
            r = sc["results"].get(kind)
            if r is None:
                es.append(math.nan)
                continue
            if "failed" in r:
                es.append(math.nan)
                bad_x.append(xi)
                bad_y.append(1e2)
                continue
            v = max(float(r["es_deg"]), 1e-4)
            es.append(v)
            if not r["stable"]:
                bad_x.append(xi)
                bad_y.append(v)
        ax.scatter(x, es, marker=MARKERS[kind], s=22, label=kind, alpha=0.8)
        if bad_x:
            ax.scatter(bad_x, bad_y, marker="x", s=70, c="red", linewidths=1.5)
    ax.scatter([], [], marker="x", c="red", label="unstable or failed")
    ax.set_yscale("log")
    ax.set_ylabel("Es (deg)")
    ax.set_xlabel(label)
    if xs is None and len(scenarios) <= 30:
        ax.set_xticks(x, [sc["name"].split(": ", 1)[-1][:28] for sc in scenarios], rotation=70)
        ax.tick_params(axis="x", labelsize=6)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"{group}: Es by controller ({len(scenarios)} scenarios)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _slug(text: str) -> str:
    keep = "".join(c if c.isalnum() else "-" for c in text.lower())
    return "-".join(p for p in keep.split("-") if p)[:60] or "group"


def write(out: Path, result: dict[str, Any]) -> list[Path]:
    """Write sweep.json, a PNG per group and index.html into ``out``; the files written."""
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "sweep.json"]
    files[0].write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
    groups: dict[str, list[dict[str, Any]]] = {}
    for sc in result["scenarios"]:
        groups.setdefault(sc["group"], []).append(sc)
    parts = [
        "<!doctype html><meta charset='utf-8'><title>hil sweep</title>",
        "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}"
        "td,th{padding:2px 8px;text-align:right}td:first-child{text-align:left}"
        ".bad{color:#b00}</style>",
        "<h1>hil sweep</h1>",
        f"<p>{result['summary']['scenarios']} scenarios;"
        f" {len(result['summary']['adaptive_worse_or_unstable'])} where the adaptive"
        " controller is worse than PID, unstable or failed (marked red).</p>",
        *_targets_html(result["scenarios"]),
    ]
    for i, (group, scs) in enumerate(groups.items()):
        png = out / f"{i:02d}-{_slug(group)}.png"
        plot_group(png, group, scs)
        files.append(png)
        parts.append(f"<h2>{html.escape(group)}</h2><img src='{png.name}' width='900'>")
        parts.append("<table><tr><th>scenario</th><th>PID Es</th><th>adaptive Es</th>")
        parts.append("<th>RS Es</th><th>IMPID Es</th><th>adaptive / PID</th><th>verdict</th>")
        parts.append("<th>targets missed</th></tr>")
        for sc in scs:
            why = verdict(sc["results"])
            v = sc.get("targets") or targets.judge(sc)
            cells = [_cell(sc["results"].get(k)) for k in ("pid", "adaptive", "rs", "impid")]
            cells.append("-" if v["ratio"] is None else f"{v['ratio']:.3g}")
            cls = " class='bad'" if why or v["missed"] else ""
            parts.append(
                f"<tr{cls}><td>{html.escape(sc['name'])}</td>"
                + "".join(f"<td>{c}</td>" for c in cells)
                + f"<td>{html.escape(why)}</td><td>{html.escape(', '.join(v['missed']))}</td></tr>"
            )
        parts.append("</table>")
    index = out / "index.html"
    index.write_text("\n".join(parts) + "\n")
    files.append(index)
    return files


def _targets_html(scenarios: list[dict[str, Any]]) -> list[str]:
    """The targets' counts and a table of every scenario that misses one."""
    counts, misses = targets.summarise(scenarios)
    by = counts["missed_by_target"]
    out = [
        f"<h2>Targets</h2><p>Adaptive stable, Es &le; {targets.ES_RATIO_MAX:g} &times; PID, and"
        f" Es &le; {targets.MOVING_RATIO_MAX:g} &times; PID on a moving tone (wander, chirp:"
        f" {counts['moving']} scenarios). {counts['met']} of {counts['scenarios']} scenarios"
        f" meet all; {counts['missed']} miss (unstable {by['stable']}, Es above the PID"
        f" bound {by['es_vs_pid']}, moving tone above half of PID {by['moving_tone']}).</p>"
    ]
    if misses:
        out.append(
            "<table><tr><th>scenario</th><th>PID Es</th><th>adaptive Es</th>"
            "<th>adaptive / PID</th><th>missed</th></tr>"
        )
        for m in misses:
            nums = [m["pid_es_deg"], m["adaptive_es_deg"], m["ratio"]]
            cells = "".join(f"<td>{'-' if x is None else f'{x:.3g}'}</td>" for x in nums)
            out.append(
                f"<tr class='bad'><td>{html.escape(m['name'])}</td>{cells}"
                f"<td>{html.escape(targets.describe(m))}</td></tr>"
            )
        out.append("</table>")
    return out


def _cell(r: dict[str, Any] | None) -> str:
    if r is None:
        return "-"
    if "failed" in r:
        return "failed"
    return f"{r['es_deg']:.3g}" + ("" if r["stable"] else " (unstable)")
