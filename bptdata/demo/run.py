""":func:`run_demo`: ingest, tokenize, stats with its HTML report, a short CPU training run,
sampling and evaluation, on a generated corpus (:func:`~bptdata.demo.corpus.generate_corpus`)."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .corpus import generate_corpus

#: marker file that says a folder was written by :func:`run_demo` (so a re-run may replace it)
DEMO_MARKER = "DEMO.json"
#: the demo's model config; its context bounds the token length tokenize keeps
DEMO_CONFIG = "tiny"
#: changes to the tiny config's [train] table for a run of about a minute on 2 CPU cores
DEMO_TRAIN = {"batch_tokens": 2048, "warmup_steps": 10, "log_every": 10}


class StageUnavailable(Exception):
    """A stage this version of bptdata does not have (or whose extra is not installed)."""


@dataclass
class StageResult:
    """One stage of the demo: where its output went, what it said, how long it took."""

    stage: str
    output: str | None
    summary: str
    seconds: float
    ran: bool = True


def _clear_previous(out: Path) -> None:
    """Let ``run_demo`` write into ``out``: new, empty, or an earlier demo's (its outputs go)."""
    import json
    import shutil

    if not out.exists() or not any(out.iterdir()):
        return
    marker = out / DEMO_MARKER
    if not marker.exists():
        raise FileExistsError(
            f"{out}: exists and was not written by bptdata demo; pick another --out or empty it"
        )
    for name in json.loads(marker.read_text()).get("outputs", []):
        target = out / name
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()


def _need(module: str, hint: str):
    import importlib

    try:
        return importlib.import_module(f"bptdata.{module}")
    except ModuleNotFoundError as exc:
        if exc.name in (f"bptdata.{module}", "torch", "ray"):
            raise StageUnavailable(f"{hint} ({exc.name} is not installed)") from exc
        raise


def _max_len_for(config: str) -> int:
    """Longest token stream the model of ``config`` trains on (BOS and EOS take two places)."""
    train = _need("train.config", "training needs the train extra: pip install 'bptdata[train]'")
    mcfg, _ = train.load_config(config)
    return int(mcfg.block_size) - 2


def _demo_config() -> dict:
    """The tiny config with :data:`DEMO_TRAIN` overriding its [train] fields."""
    return {"base": DEMO_CONFIG, "train": dict(DEMO_TRAIN)}


def run_demo(
    out_dir: str | os.PathLike = "demo-out",
    *,
    seed: int = 0,
    workers: int | None = None,
    engine: str = "local",
    address: str | None = None,
    train_steps: int = 60,
    num_points: int = 50_000,
    samples: int = 2,
    max_tokens: int | None = None,
    log: Callable[[str], None] | None = None,
) -> list[StageResult]:
    """Generate a corpus and run the whole chain on it; return one :class:`StageResult` per stage.

    Writes into ``out_dir``: ``corpus/`` (:func:`generate_corpus`), ``meshes/`` (ingest with the
    default preset), ``train/`` (tokenize, sequences up to the tiny model's context),
    ``report-meshes/`` and ``report-train/`` (stats HTML reports: open ``index.html``), ``run/``
    (a short CPU training run of the tiny config), ``samples/`` (meshes sampled from the point
    clouds of a few corpus assets) and ``eval.json`` (their Chamfer and Hausdorff distances).
    A stage this installation lacks is reported as skipped, with the reason.

    Parameters
    ----------
    out_dir : path-like
        Output folder: new, empty, or written by an earlier demo (its outputs are replaced).
    seed : int
        Seed of the corpus and of sampling.
    workers : int, optional
        Workers of ingest and tokenize; all CPUs by default.
    engine, address : str
        ``"local"`` or ``"ray"`` for ingest and tokenize (see :func:`bptdata.run.engine.run_units`).
    train_steps : int
        Optimizer steps of the training run (about a minute on 2 CPU cores at the default).
    num_points : int
        Surface points stored per training mesh (paper: 50000).
    samples : int
        Corpus assets whose point clouds are sampled back into meshes.
    max_tokens : int, optional
        Longest sampled stream; the model's context by default.
    log : callable, optional
        Where progress lines go; ``print`` by default.

    Raises
    ------
    FileExistsError
        When ``out_dir`` holds files that an earlier demo did not write.

    Example
    -------
    >>> for r in run_demo("demo-out"):  # doctest: +SKIP
    ...     print(r.stage, r.output)
    """
    import json
    import time

    say = log or print
    out = Path(out_dir)
    _clear_previous(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = workers or os.cpu_count() or 1
    results: list[StageResult] = []
    written: set[str] = set()

    def run(stage: str, fn: Callable[[], tuple[Path | None, str]]) -> bool:
        t0 = time.perf_counter()
        try:
            output, summary = fn()
            ran = True
        except StageUnavailable as exc:
            output, summary, ran = None, f"skipped: {exc}", False
        r = StageResult(
            stage, None if output is None else str(output), summary, time.perf_counter() - t0, ran
        )
        results.append(r)
        if output is not None:
            written.add(Path(output).relative_to(out).parts[0])
        (out / DEMO_MARKER).write_text(
            json.dumps({"seed": seed, "outputs": sorted(written)}, indent=2) + "\n"
        )
        where = f"  -> {output}" if output is not None else ""
        say(f"[demo] {stage}: {summary} ({r.seconds:.1f} s){where}")
        return ran

    corpus_dir, meshes, train_dir = out / "corpus", out / "meshes", out / "train"
    run_dir, samples_dir = out / "run", out / "samples"
    state: dict = {}

    def corpus_stage():
        c = generate_corpus(corpus_dir, seed=seed)
        state["corpus"] = c
        return c.root, (
            f"{len(c.artist)} artist-like, {len(c.duplicate)} duplicate, {len(c.scan)} "
            f"scan-like and {len(c.broken)} broken files (labels.csv)"
        )

    def ingest_stage():
        ingest = _need("ingest.stage", "bptdata ingest is not in this version")
        m = ingest.ingest([corpus_dir], meshes, workers=workers, engine=engine, address=address)
        c = m["counts"]
        reasons = ", ".join(f"{k} {v}" for k, v in c["reasons"].items())
        return (
            meshes,
            f"{c['discovered']} files: {c['kept']} kept, {c['rejected']} rejected ({reasons})",
        )

    def tokenize_stage():
        from ..tokenize import tokenize_dataset

        try:
            max_len = _max_len_for(DEMO_CONFIG)
        except StageUnavailable:
            max_len = 9600
        m = tokenize_dataset(
            meshes,
            train_dir,
            max_len=max_len,
            num_points=num_points,
            workers=workers,
            engine=engine,
            address=address,
            shard_rows=16,
        )
        c = m["counts"]
        return train_dir, (
            f"{c['kept']} training sequences (up to {max_len} tokens), {c['rejected']} rejected"
        )

    def stats_stage(dataset: Path, report: Path):
        stats = _need("stats.compute", "bptdata stats is not in this version")
        reporting = _need("stats.report", "the stats HTML report is not in this version")
        result = stats.compute_stats(dataset, samples=12, seed=seed)
        index = reporting.write_report(result, report)
        return report, f"report {index}"

    def train_stage():
        train = _need("train.loop", "training needs the train extra: pip install 'bptdata[train]'")
        config = _demo_config()
        r = train.train(
            train_dir,
            run_dir,
            config=config,
            max_steps=train_steps,
            device="cpu",
            log=lambda s: say(f"  {s}"),
        )
        losses = r["losses"]
        first, last = (losses[0], losses[-1]) if losses else (float("nan"), float("nan"))
        return run_dir, f"{r['step']} steps, loss {first:.2f} -> {last:.2f}, {r['checkpoint']}"

    def sample_stage():
        sampling = _need(
            "train.sampler", "sampling needs the train extra: pip install 'bptdata[train]'"
        )
        inputs = [corpus_dir / p for p in state["corpus"].artist[:samples]]
        rows = sampling.sample(
            run_dir,
            inputs,
            samples_dir,
            seed=seed,
            max_tokens=max_tokens,
            log=lambda s: say(f"  {s}"),
        )
        ok = [r for r in rows if r.get("output")]
        faces = ", ".join(str(r.get("faces")) for r in ok)
        return samples_dir, f"{len(ok)} of {len(rows)} sampled meshes decoded (faces: {faces})"

    def eval_stage():
        evaluate = _need("train.eval", "bptdata eval is not in this version")
        ref = out / "samples-reference"
        ref.mkdir(exist_ok=True)
        for p in state["corpus"].artist[:samples]:
            src = corpus_dir / p
            (ref / src.name).write_bytes(src.read_bytes())
        res = evaluate.evaluate(samples_dir, ref)
        (out / "eval.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
        return out / "eval.json", _eval_summary(res)

    run("corpus", corpus_stage)
    if run("ingest", ingest_stage):
        run("stats (meshes)", lambda: stats_stage(meshes, out / "report-meshes"))
        run("tokenize", tokenize_stage)
        run("stats (train)", lambda: stats_stage(train_dir, out / "report-train"))
        if run("train", train_stage):
            if run("sample", sample_stage):
                run("eval", eval_stage)
    return results


def _eval_summary(res) -> str:
    if isinstance(res, dict):
        keys = [k for k in ("chamfer", "hausdorff", "mean_chamfer", "mean_hausdorff") if k in res]
        if keys:
            return ", ".join(f"{k} {res[k]:.4f}" for k in keys)
    return "distances written"


def render_results(results: list[StageResult]) -> str:
    """The demo's closing table: stage, seconds, where its output went."""
    lines = [f"{'stage':<16} {'seconds':>8}  output", "-" * 72]
    for r in results:
        lines.append(f"{r.stage:<16} {r.seconds:>8.1f}  {r.output or r.summary}")
    return "\n".join(lines)
