"""The statistics of :func:`~bptdata.stats.compute.compute_stats` as terminal tables or JSON."""

from __future__ import annotations

import json

from .groups import describe_groups
from .shard import LABELS


def _fmt(x, digits: int = 0) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and digits:
        return f"{x:.{digits}f}"
    return f"{int(round(x)):,}"


AVD_SHOWN = (1, 2, 4, 8, 16, 32, 64)


def render_terminal(stats: dict) -> str:
    """The statistics of :func:`compute_stats` as plain-text tables."""
    lines = []
    c = stats["counts"]
    lines.append(f"dataset  {stats['dataset']}  ({stats['kind']})")
    lines.append("")
    lines.append("outcomes")
    lines.append(f"  {'discovered':<38}{_fmt(c['discovered']):>10}")
    lines.append(f"  {'kept':<38}{_fmt(c['kept']):>10}")
    lines.append(f"  {'rejected':<38}{_fmt(c['rejected']):>10}")
    if c["by_stage"]:
        lines.append("  rejects by stage / reason")
        for stage, reasons in c["by_stage"].items():
            for reason, n in reasons.items():
                lines.append(f"    {stage + ' / ' + reason:<36}{_fmt(n):>10}")
    elif c["reasons"]:
        for reason, n in c["reasons"].items():
            lines.append(f"    {reason:<36}{_fmt(n):>10}")
    lines.append("")
    lines.append(f"distributions over {_fmt(c['rows_read'])} kept meshes")
    d = stats["distributions"]
    head = f"  {'':<10}{'min':>9}{'p10':>9}{'p50':>9}{'mean':>10}{'p90':>9}{'p99':>9}{'max':>9}"
    lines.append(head)
    for name in ("faces", "vertices", "tokens", "ratio"):
        s = d[name]
        q = s["quantiles"]
        digits = 3 if name == "ratio" else 0
        row = [s["min"], q["p10"], q["p50"], s["mean"], q["p90"], q["p99"], s["max"]]
        cells = [_fmt(float(x) if x is not None else None, digits) for x in row]
        lines.append(
            f"  {name:<10}{cells[0]:>9}{cells[1]:>9}{cells[2]:>9}{cells[3]:>10}"
            f"{cells[4]:>9}{cells[5]:>9}{cells[6]:>9}"
        )
    qd = (stats.get("quality") or {}).get("distribution")
    if qd:  # the quality score (0..1), in datasets that store it
        row = [qd["min"], *(qd["quantiles"][k] for k in ("p10", "p50")), qd["mean"]]
        row += [qd["quantiles"]["p90"], qd["quantiles"]["p99"], qd["max"]]
        cells = [_fmt(x, 3) for x in row]
        lines.append(
            f"  {'quality':<10}"
            + "".join(f"{c:>{w}}" for c, w in zip(cells, (9, 9, 9, 10, 9, 9, 9)))
        )
        th = stats["quality"]["threshold"]
        if th is not None:
            lines.append(f"  (quality: the decimated_scan filter rejects below {th})")
    if not d["faces"]["quantiles_exact"]:
        lines.append(f"  (quantiles from a uniform sample of {stats['config']['reservoir']:,})")
    if stats.get("groups"):
        lines.append("")
        lines.append(describe_groups(stats["groups"]))
    lines.append("")
    t = stats["totals"]
    r = stats["ratio"]["total"]
    lines.append(
        f"compression ratio  {_fmt(r, 4)}  = {t['tokens']:,} tokens / (9 x {t['faces']:,} faces)"
    )
    lines.append("")
    lines.append("meshes within a token budget (BPT tokens, no BOS/EOS)")
    for row in stats["token_limits"]:
        share = "-" if row["share"] is None else f"{100 * row['share']:.1f}%"
        lines.append(f"  <= {row['limit']:<8}{_fmt(row['meshes']):>10}{share:>9}")
    tz = stats["tokenizers"]
    if tz["rows"]:
        lines.append("")
        lines.append(
            f"tokenizer comparison on {tz['meshes']:,} meshes, {tz['faces']:,} faces"
            " (ratio = tokens / 9 x faces)"
        )
        lines.append(f"  {'tokenizer':<28}{'tokens':>12}{'ratio':>9}{'mean/mesh':>11}{'paper':>8}")
        for row in tz["rows"]:
            paper = "" if row["paper"] is None else f"{row['paper']:.2f}"
            lines.append(
                f"  {row['label']:<28}{row['tokens']:>12,}{row['ratio']:>9.4f}"
                f"{row['mean_ratio']:>11.4f}{paper:>8}"
            )
        avd = stats["avd"]["pairs"]
        if avd:
            lines.append("")
            lines.append(
                "AVD@t (mean distance to each of the t previous vertices, quantized units)"
            )
            ts = [x for x in AVD_SHOWN if x <= len(stats["avd"]["t"])]
            lines.append(f"  {'order':<28}" + "".join(f"{'@' + str(x):>8}" for x in ts))
            for name, curve in avd.items():
                vals = "".join(
                    f"{'-' if curve[x - 1] is None else format(curve[x - 1], '.2f'):>8}" for x in ts
                )
                lines.append(f"  {LABELS[name]:<28}{vals}")
    for w in stats["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines) + "\n"


def to_json(stats: dict) -> str:
    """``stats`` as indented JSON (what ``bptdata stats --json`` prints)."""
    return json.dumps(stats, indent=2, sort_keys=False)
