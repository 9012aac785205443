"""The HTML report of ``bptdata stats --report OUT``: tables, PNG plots and mesh thumbnails.

``OUT/index.html`` shows the tables of :func:`bptdata.stats.render_terminal`, plots made with
matplotlib (Agg backend: histograms of faces, vertices, tokens and ratios, the AVD@t curves, ratio
against faces, the tokenizer comparison) and thumbnails from :mod:`bptdata.stats.render`: a grid of
sampled kept meshes and, per reject reason, a sample of rejected ones, so a curator can check the
filter by eye. Rejected rows carry no geometry; their source file is re-loaded and preprocessed
when the dataset's input folder can be found (see :func:`find_reject_geometry`), else the page
shows the reason and says why there is no picture.
"""

from __future__ import annotations

import html
import os
from pathlib import Path

import numpy as np

from ..dataset import shard_file
from ..errors import named
from .groups import group_members, group_sheet
from .lookup import find_reject_geometry, read_row
from .render import save_thumbnail
from .shard import LABELS, TOKEN_LIMITS
from .terminal import render_terminal

IMG = "img"
#: the file that marks a folder as a report bptdata wrote (a re-run may then replace it)
MARK = ".bptdata-report"


def check_report_folder(out: str | os.PathLike) -> Path:
    """Refuse ``out`` unless it is missing, empty or a report bptdata wrote, as ingest refuses
    a folder it did not write: a report replaces ``index.html`` and ``img/``, a user's own.

    Raises
    ------
    ValueError
        Naming the folder and a file in it.
    """
    out = Path(out)
    if not out.exists():
        return out
    if not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder; give a new --report folder")
    if (out / MARK).is_file():
        return out
    index = out / "index.html"
    if index.is_file() and "<title>bptdata stats:" in index.read_text(errors="replace")[:4096]:
        return out  # a report written before the mark existed
    entries = sorted(p.name for p in out.iterdir())
    if entries:
        raise ValueError(
            f"{out}: is not empty and is no bptdata report (e.g. {entries[0]}); give a new or "
            "empty --report folder"
        )
    return out


# ---------------------------------------------------------------------------- plots


def _plots(stats: dict, img: Path) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    made = []

    def save(fig, name, title):
        fig.tight_layout()
        fig.savefig(img / name, dpi=100)
        plt.close(fig)
        made.append((f"{IMG}/{name}", title))

    d = stats["distributions"]
    for key, xlabel in (("faces", "faces"), ("vertices", "vertices"), ("tokens", "BPT tokens")):
        h = d[key]["hist"]
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.stairs(h["counts"], h["edges"], fill=True, color="#5b84c4")
        ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("meshes")
        nz = np.flatnonzero(h["counts"])
        if len(nz):
            lo, hi = h["edges"][nz[0]], h["edges"][nz[-1] + 1]
            if key == "tokens":
                hi = max(hi, 2 * max(TOKEN_LIMITS.values()))
            ax.set_xlim(max(lo / 2, 0.5), hi * 2)
        if key == "tokens":
            for label, lim in TOKEN_LIMITS.items():
                ax.axvline(lim, color="#c44", lw=0.8, ls="--")
                ax.text(
                    lim,
                    ax.get_ylim()[1],
                    label,
                    fontsize=7,
                    color="#c44",
                    rotation=90,
                    va="top",
                    ha="right",
                )
        save(fig, f"hist_{key}.png", f"{xlabel} per mesh")
    h = d["ratio"]["hist"]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.stairs(h["counts"], h["edges"], fill=True, color="#5b9c6c")
    ax.set_xlim(0, 0.7)
    ax.set_xlabel("tokens / (9 x faces)")
    ax.set_ylabel("meshes")
    if stats["ratio"]["total"] is not None:
        ax.axvline(stats["ratio"]["total"], color="k", lw=1, label="total")
        ax.legend(fontsize=8)
    save(fig, "hist_ratio.png", "compression ratio per mesh")

    sc = stats["scatter"]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.scatter(sc["faces"], sc["ratio"], s=4, alpha=0.5, color="#5b84c4")
    ax.set_xscale("log")
    ax.set_xlabel("faces")
    ax.set_ylabel("tokens / (9 x faces)")
    save(fig, "ratio_vs_faces.png", "compression ratio against faces")

    avd = stats["avd"]["pairs"]
    if avd:
        fig, ax = plt.subplots(figsize=(5.5, 3.5))
        t = stats["avd"]["t"]
        colors = {"vanilla": "#4c72b0", "amt": "#dd8452", "bpt": "#55a868"}
        for name, curve in avd.items():
            y = [np.nan if c is None else c for c in curve]
            base = name.removesuffix("_zyx")
            ax.plot(
                t,
                y,
                label=LABELS[name] + ("" if name != base or base == "bpt" else ", reference order"),
                ls="--" if name != base else "-",
                color=colors.get(base),
            )
        ax.set_xlabel("t (previous vertices)")
        ax.set_ylabel("AVD@t (quantized units)")
        ax.legend(fontsize=7)
        save(fig, "avd.png", "AVD@t: mean distance to the t previous vertices")
    rows = stats["tokenizers"]["rows"]
    if rows:
        fig, ax = plt.subplots(figsize=(5.5, 3.2))
        names = [r["label"] for r in rows]
        ax.barh(names, [r["ratio"] for r in rows], color="#8a6bbf")
        for i, r in enumerate(rows):
            ax.text(r["ratio"], i, f" {r['ratio']:.3f}", va="center", fontsize=8)
        ax.invert_yaxis()
        ax.set_xlim(0, 1.15)
        ax.set_xlabel("tokens / (9 x faces)")
        save(fig, "tokenizers.png", "compression ratio by tokenizer")
    return made


# ---------------------------------------------------------------------------- page


_CSS = """
body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1280px}
h1{font-size:20px} h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ddd}
pre{background:#f6f6f6;padding:10px;font-size:12px;overflow-x:auto}
.plots img{width:420px;margin:4px;border:1px solid #eee}
.grid{display:flex;flex-wrap:wrap;gap:8px}
figure{margin:0;width:180px;font-size:11px;word-break:break-all}
figure img{width:176px;height:176px;border:1px solid #ddd;background:#fff}
.missing{width:176px;height:176px;border:1px dashed #bbb;display:flex;align-items:center;
justify-content:center;text-align:center;color:#777;padding:4px;box-sizing:border-box}
.note{color:#666;font-size:13px}
"""


def write_report(
    stats: dict,
    out: str | os.PathLike,
    *,
    thumb_size: int = 176,
    max_reject_thumbs: int = 6,
) -> Path:
    """Write ``out/index.html`` with plots and thumbnails for the result of ``compute_stats``.

    Parameters
    ----------
    stats : dict
        What :func:`bptdata.stats.compute_stats` returned; its ``dataset`` folder must still
        exist (thumbnails read their rows from it).
    out : path-like
        Folder to write (created); images go to ``out/img/``.
    thumb_size : int
        Thumbnail width and height in pixels.
    max_reject_thumbs : int
        Rejected meshes shown per reason.

    Returns
    -------
    Path of ``index.html``.

    Raises
    ------
    ValueError
        When ``out`` is a folder that is not empty and no bptdata report
        (:func:`check_report_folder`).
    OSError
        With the file (else ``out``) named, when the disk is full or read-only.
    """
    out = check_report_folder(out)
    try:
        return _write(stats, out, thumb_size, max_reject_thumbs)
    except OSError as exc:  # matplotlib's and PIL's writes name no file
        raise named(exc, out) from exc


def _write(stats: dict, out: Path, thumb_size: int, max_reject_thumbs: int) -> Path:
    img = out / IMG
    img.mkdir(parents=True, exist_ok=True)
    (out / MARK).write_text("written by bptdata stats --report; a re-run replaces this folder\n")
    dataset = Path(stats["dataset"])
    esc = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>bptdata stats: {esc(dataset.name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>bptdata stats: {esc(str(dataset))} ({esc(stats['kind'])} dataset)</h1>",
        "<h2>Summary</h2>",
        f"<pre>{esc(render_terminal(stats))}</pre>",
        "<h2>Plots</h2><div class='plots'>",
    ]
    for src, title in _plots(stats, img):
        parts.append(f"<img src='{esc(src)}' alt='{esc(title)}' title='{esc(title)}'>")
    parts.append("</div>")

    # kept meshes
    kept = stats["samples"]["kept"]
    rej = stats["samples"]["rejected"]
    # with several input roots two samples may share a source: captions then name the root
    several = any(s.get("root") for s in [*kept, *(s for v in rej.values() for s in v)])

    def where(s: dict) -> str:
        root = s.get("root")
        return s["source"] + (f" (input {root})" if several and root is not None else "")

    parts.append(f"<h2>Kept meshes ({len(kept)} sampled of {stats['counts']['rows_read']:,})</h2>")
    parts.append("<div class='grid'>")
    for k, s in enumerate(kept):
        cap = f"{esc(where(s))}<br>{s['num_faces']:,} faces, {s['num_tokens']:,} tokens"
        try:
            row = read_row(shard_file(dataset, s["shard"]), s["row"], ["vertices", "faces"])
            name = f"kept-{k:03d}.png"
            save_thumbnail(row["vertices"], row["faces"], img / name, thumb_size)
            parts.append(
                f"<figure><img src='{IMG}/{name}' alt='{esc(where(s))}'>"
                f"<figcaption>{cap}</figcaption></figure>"
            )
        except Exception as exc:  # noqa: BLE001 - one bad row must not sink the page
            parts.append(
                f"<figure><div class='missing'>no thumbnail: {esc(str(exc))}</div>"
                f"<figcaption>{cap}</figcaption></figure>"
            )
    parts.append("</div>")

    parts += _groups(stats, dataset, img, thumb_size)

    # the kept meshes of the lowest quality score: what a stricter cut would drop first
    lowest = (stats.get("quality") or {}).get("lowest_kept") or []
    if lowest:
        th = stats["quality"]["threshold"]
        th_text = "" if th is None else f", threshold {th}"
        parts.append(
            f"<h2>Kept meshes closest to the quality threshold ({len(lowest)} lowest{th_text})</h2>"
        )
        parts.append("<div class='grid'>")
        for k, s in enumerate(lowest):
            cap = f"{esc(where(s))}<br>quality {s['quality']:.3f}, {s['num_faces']:,} faces"
            parts.append(_thumb(dataset, s, img, f"quality-{k:03d}.png", cap, where(s), thumb_size))
        parts.append("</div>")

    # rejected meshes per reason
    parts.append("<h2>Rejected meshes by reason</h2>")
    if not rej:
        parts.append("<p class='note'>No rejects.</p>")
    counts = stats["counts"]["reasons"]
    no_geometry = 0
    for reason, items in rej.items():
        parts.append(
            f"<h3>{esc(reason)} ({counts.get(reason, len(items)):,} rejected, "
            f"{min(len(items), max_reject_thumbs)} shown)</h3><div class='grid'>"
        )
        for k, s in enumerate(items[:max_reject_thumbs]):
            cap = f"{esc(where(s))}<br>{esc(s['stage'])}: {esc(s['detail'])}"
            v, f = find_reject_geometry(dataset, s["source"], s["stage"], s.get("root"))
            if v is not None:
                name = f"reject-{_slug(reason)}-{k:02d}.png"
                try:
                    save_thumbnail(v, f, img / name, thumb_size)
                    parts.append(
                        f"<figure><img src='{IMG}/{name}' alt='{esc(where(s))}'>"
                        f"<figcaption>{cap}</figcaption></figure>"
                    )
                    continue
                except Exception as exc:  # noqa: BLE001
                    f = f"render failed: {exc}"
            no_geometry += 1
            parts.append(
                f"<figure><div class='missing'>no thumbnail: {esc(str(f))}</div>"
                f"<figcaption>{cap}</figcaption></figure>"
            )
        parts.append("</div>")
    if no_geometry:
        parts.append(
            "<p class='note'>Rejected rows hold no geometry. A thumbnail is drawn only when the "
            "source file is found under an input folder named in the manifest (or in the meshes "
            f"dataset a training dataset was made from); {no_geometry} shown without one.</p>"
        )
    parts.append("</body></html>\n")
    index = out / "index.html"
    index.write_text("\n".join(parts), encoding="utf-8")
    return index


def _thumb(dataset: Path, s: dict, img: Path, name: str, cap: str, alt: str, size: int) -> str:
    """A kept row's thumbnail figure (or a note why there is none)."""
    esc = html.escape
    try:
        row = read_row(shard_file(dataset, s["shard"]), s["row"], ["vertices", "faces"])
        save_thumbnail(row["vertices"], row["faces"], img / name, size)
        return f"<figure><img src='{IMG}/{name}' alt='{esc(alt)}'><figcaption>{cap}</figcaption></figure>"
    except Exception as exc:  # noqa: BLE001 - one bad row must not sink the page
        return (
            f"<figure><div class='missing'>no thumbnail: {esc(str(exc))}</div>"
            f"<figcaption>{cap}</figcaption></figure>"
        )


def _groups(stats: dict, dataset: Path, img: Path, size: int, shown: int = 4) -> list[str]:
    """The largest near-duplicate groups, one row of thumbnails each (representative first)."""
    largest = ((stats.get("groups") or {}).get("largest") or [])[:shown]
    if not largest:
        return []
    esc = html.escape
    head = f"<h2>Near-duplicate groups (the {len(largest)} largest, representative first)</h2>"
    try:
        members = group_members(dataset, [g for g, _ in largest])
        group_sheet(members, img / "groups.png", size=size)
    except Exception as exc:  # noqa: BLE001 - one bad row must not sink the page
        return [head, f"<p class='note'>no thumbnails: {esc(str(exc))}</p>"]
    rows = ", ".join(f"{esc(g)} ({n} members)" for g, n in largest)
    return [
        head,
        f"<p class='note'>One row per group: {rows}.</p>",
        f"<img src='{IMG}/groups.png'>",
    ]


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in s)[:40]
