"""The held-out tables of scripts/fit_quality.py: per class, per artist pack, per reduction tool,
the ROC (AUC and keep rates at a few cuts) and the score's reliability, beside the baseline.

"kept" is what the default preset's whole filter chain keeps, the ``decimated_scan`` rule at
the cut given and the cheaper rules before it (meshes under ``quality_min_faces`` faces are
never judged by the score).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from bptdata.ingest.config import FilterConfig
from bptdata.ingest.filters import apply_filters

#: the cuts the ROC table shows
CUTS = [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9]
#: the default preset's cut. A cut picked by a rule on the held-out scores moves with single
#: files (keep 95% of every pack of 10 or more, where a pack of 21 loses 5 points to one file:
#: 0.08 to 0.14 in five fits on regenerated meshes; keep 98% of the artist files: 0.27, where
#: 0.20 keeps five files more), while at 0.20 those five fits kept 98.5 to 98.8% of the artist
#: files and rejected 96.8 to 97.3% of the scan-derived meshes: so a fixed cut
DEFAULT_CUT = 0.20
#: the targets the tables are read against: this share of artist files kept, and of each pack
#: of 10 or more
ARTIST_KEEP, PACK_KEEP, PACK_MIN = 0.98, 0.95, 10
#: the strict cut rejects this share of scan-derived meshes at least
STRICT_REJECT = 0.98


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """ROC AUC: the chance that a random positive scores above a random negative (ties half)."""
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    both = np.concatenate([pos, neg])
    order = both.argsort(kind="stable")
    ranks = np.empty(len(both))
    ranks[order] = np.arange(1, len(both) + 1)
    for v in np.unique(both):  # ties share their mean rank
        m = both == v
        if m.sum() > 1:
            ranks[m] = ranks[m].mean()
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / len(pos) / len(neg))


class Outcome:
    """Which rows the default chain keeps at a given cut of a score."""

    def __init__(self, rows: list[dict]):
        cfg = FilterConfig()
        others = FilterConfig(rules=tuple(n for n in cfg.rules if n != "decimated_scan"))
        self.small = np.array([r["num_faces"] < cfg.quality_min_faces for r in rows])
        self.passes = np.array([apply_filters(r, others) is None for r in rows])

    def kept(self, s: np.ndarray, cut: float) -> np.ndarray:
        return self.passes & ((s >= cut) | self.small)


def _pct(m: np.ndarray) -> str:
    return f"{100 * np.mean(m):5.1f}%" if len(m) else "    -"


def pick_cuts(rows, s, out: Outcome) -> tuple[float, float]:
    """The default cut (DEFAULT_CUT; the cuts two rules would pick are printed beside it) and
    the strict one (the lowest that rejects STRICT_REJECT of the scan-derived meshes, the
    default at least), on a 0.01 grid of the held-out scores (so the figures at it are
    slightly optimistic)."""
    y = np.array([r["label"] for r in rows])
    scan = np.array([r["group"].startswith("scan:") for r in rows])
    g = np.array([r["group"] for r in rows])
    packs = [m for p in set(g[y == 1]) if (m := (g == p) & (y == 1)).sum() >= PACK_MIN]
    grid = np.round(np.arange(0.01, 0.99, 0.01), 2)
    artist = [float(c) for c in grid if out.kept(s, c)[y == 1].mean() >= ARTIST_KEEP]
    every = [c for c in artist if all(out.kept(s, c)[m].mean() >= PACK_KEEP for m in packs)]
    print(
        f"highest cut keeping {ARTIST_KEEP:.0%} of the artist files: {max(artist, default=0)}; "
        f"and {PACK_KEEP:.0%} of every pack of {PACK_MIN}+: {max(every, default=0)}"
    )
    strict = next((float(c) for c in grid if (~out.kept(s, c))[scan].mean() >= STRICT_REJECT), 0.98)
    return DEFAULT_CUT, max(strict, DEFAULT_CUT)  # never looser than the default


def report(rows, s, base, default=None, strict=None) -> dict:
    """Print every table; return the cuts used ``{"default": .., "strict": ..}``."""
    out = Outcome(rows)
    y = np.array([r["label"] for r in rows])
    d, st = pick_cuts(rows, s, out)
    default, strict = default if default is not None else d, strict if strict is not None else st
    bd = pick_cuts(rows, base, out)[0] if base is not None else None
    kd, ks = out.kept(s, default), out.kept(s, strict)
    kb = out.kept(base, bd) if base is not None else None
    scan = np.array([r["group"].startswith("scan:") for r in rows])
    print(f"\ncuts: default {default}, strict {strict}" + (f", baseline {bd}" if bd else ""))

    def line(name, ix, reject):
        ix = np.asarray(ix, dtype=np.int64)
        f = (lambda k: ~k[ix]) if reject else (lambda k: k[ix])
        cells = [_pct(f(kd)), _pct(f(ks))] + ([_pct(f(kb))] if kb is not None else [])
        print(f"{name[:40]:40s} {len(ix):5d} " + " ".join(f"{c:>8s}" for c in cells))

    head = "default   strict" + ("  baseline" if kb is not None else "")
    print(f"\nartist files kept, per pack          files  {head}")
    line("all artist files", np.flatnonzero(y == 1), False)
    by = defaultdict(list)
    for i, r in enumerate(rows):
        if r["label"] == 1:
            by[r["group"]].append(i)
    for g, ix in sorted(by.items()):
        line(g, ix, False)
    print(f"\npoor meshes rejected, per class       meshes  {head}")
    line("all poor meshes", np.flatnonzero(y == 0), True)
    line("scan- and sculpt-derived", np.flatnonzero(scan), True)
    for kind in ("scan", "sculpt", "mc", "remesh"):
        line(f"kind {kind} (all)", [i for i, r in enumerate(rows) if r["kind"] == kind], True)
        line(
            f"kind {kind} as in corpus",
            [i for i, r in enumerate(rows) if r["kind"] == kind and r["target"] == -1],
            True,
        )
    print(
        f"\npoor meshes rejected, per tool        meshes  {head}   AUC ours"
        + ("  AUC base" if base is not None else "")
    )
    pos = np.flatnonzero(y == 1)
    tools = sorted({r["tool"] for r in rows if r["label"] == 0 and r["tool"]})
    for t in tools:
        ix = np.array([i for i, r in enumerate(rows) if r["tool"] == t])
        for name, sel in ((t, ix), (t + " (scan-derived)", ix[scan[ix]])):
            if not len(sel):
                continue
            a = f"   {auc(s[pos], s[sel]):.3f}"
            b = f"    {auc(base[pos], base[sel]):.3f}" if base is not None else ""
            line(name, sel, True)
            print(f"{'':40s} {'':5s}   AUC{a}{b}")
    print("\nROC, held out: share of artist files kept / scan-derived meshes rejected at a cut")
    print(
        f"{'cut':>6s}  {'ours artist':>11s} {'ours scans':>10s}"
        + (f"  {'base artist':>11s} {'base scans':>10s}" if base is not None else "")
    )
    for c in CUTS:
        k = out.kept(s, c)
        cells = f"{_pct(k[y == 1]):>11s} {_pct(~k[scan]):>10s}"
        if base is not None:
            kb2 = out.kept(base, c)
            cells += f"  {_pct(kb2[y == 1]):>11s} {_pct(~kb2[scan]):>10s}"
        print(f"{c:6.2f}  {cells}")
    print(
        f"AUC artist vs scan-derived: ours {auc(s[pos], s[scan]):.4f}"
        + (f", baseline {auc(base[pos], base[scan]):.4f}" if base is not None else "")
    )
    print("\nreliability of the score (held out, all rows): share artist-made per score bin")
    print(f"{'score':>9s} {'rows':>5s} {'mean score':>10s} {'artist':>7s}")
    edges = np.linspace(0, 1, 11)
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (s >= lo) & ((s < hi) | (hi == 1))
        if m.any():
            print(f"{lo:.1f}-{hi:.1f} {m.sum():5d} {s[m].mean():10.3f} {y[m].mean():7.3f}")
    g = np.array([r["group"] for r in rows])
    for p in sorted(set(g[y == 1])):
        m = (g == p) & (y == 1)
        if m.sum() >= PACK_MIN and kd[m].mean() < PACK_KEEP:
            print(f"pack under {PACK_KEEP:.0%} at the default cut: {p} {kd[m].mean():.1%}")
    print("\nartist files lost at the default cut (held-out score):")
    for i in np.argsort(s, kind="stable"):
        if rows[i]["label"] == 1 and not kd[i]:
            print(f"  {s[i]:.3f}  {rows[i]['id']}  faces={rows[i]['num_faces']}")
    return {"default": default, "strict": strict}
