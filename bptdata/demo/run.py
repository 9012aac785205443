""":func:`run_demo`: ingest, tokenize, stats with its HTML report, a short CPU training run,
sampling and evaluation, on a generated corpus (:func:`~bptdata.demo.corpus.generate_corpus`)."""

from __future__ import annotations

import json
import os
import time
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
    demo = _Demo(Path(out_dir), seed, workers or os.cpu_count() or 1, engine, address, log or print)
    demo.run("corpus", demo.corpus)
    if demo.run("ingest", demo.ingest):
        demo.run("stats (meshes)", lambda: demo.stats(demo.meshes, demo.out / "report-meshes"))
        demo.run("tokenize", lambda: demo.tokenize(num_points))
        demo.run("stats (train)", lambda: demo.stats(demo.train_dir, demo.out / "report-train"))
        if demo.run("train", lambda: demo.train(train_steps)):
            if demo.run("sample", lambda: demo.sample(samples, max_tokens)):
                demo.run("eval", lambda: demo.eval(samples))
    return demo.results


class _Demo:
    """One demo run: its folders, the settings every stage shares, and the results so far.

    Each stage is a method returning ``(output path or None, one-line summary)``; :meth:`run`
    times it, records it in :data:`DEMO_MARKER` (so a re-run may replace what it wrote) and
    turns a missing extra into a skipped stage.
    """

    def __init__(self, out: Path, seed: int, workers: int, engine: str, address, say) -> None:
        _clear_previous(out)
        out.mkdir(parents=True, exist_ok=True)
        self.out, self.seed, self.workers, self.say = out, seed, workers, say
        self.where = {"workers": workers, "engine": engine, "address": address}
        self.corpus_dir, self.meshes, self.train_dir = out / "corpus", out / "meshes", out / "train"
        self.run_dir, self.samples_dir = out / "run", out / "samples"
        self.results: list[StageResult] = []
        self.written: set[str] = set()
        self.generated = None  # the corpus, once made

    def run(self, stage: str, fn: Callable[[], tuple[Path | None, str]]) -> bool:
        """Run one stage; True when it ran (not skipped for a missing extra)."""
        t0 = time.perf_counter()
        try:
            output, summary = fn()
            ran = True
        except StageUnavailable as exc:
            output, summary, ran = None, f"skipped: {exc}", False
        seconds = time.perf_counter() - t0
        self.results.append(
            StageResult(stage, None if output is None else str(output), summary, seconds, ran)
        )
        if output is not None:
            self.written.add(Path(output).relative_to(self.out).parts[0])
        marker = {"seed": self.seed, "outputs": sorted(self.written)}
        (self.out / DEMO_MARKER).write_text(json.dumps(marker, indent=2) + "\n")
        where = f"  -> {output}" if output is not None else ""
        self.say(f"[demo] {stage}: {summary} ({seconds:.1f} s){where}")
        return ran

    def corpus(self):
        c = self.generated = generate_corpus(self.corpus_dir, seed=self.seed)
        return c.root, (
            f"{len(c.artist)} artist-like, {len(c.duplicate)} duplicate, {len(c.scan)} "
            f"scan-like and {len(c.broken)} broken files (labels.csv)"
        )

    def ingest(self):
        ingest = _need("ingest.stage", "bptdata ingest is not in this version")
        c = ingest.ingest([self.corpus_dir], self.meshes, **self.where)["counts"]
        reasons = ", ".join(f"{k} {v}" for k, v in c["reasons"].items())
        summary = f"{c['discovered']} files: {c['kept']} kept, {c['rejected']} rejected ({reasons})"
        return self.meshes, summary

    def tokenize(self, num_points: int):
        from ..tokenize import tokenize_dataset

        try:
            max_len = _max_len_for(DEMO_CONFIG)
        except StageUnavailable:
            max_len = 9600
        c = tokenize_dataset(
            self.meshes,
            self.train_dir,
            max_len=max_len,
            num_points=num_points,
            shard_rows=16,
            **self.where,
        )["counts"]
        return self.train_dir, (
            f"{c['kept']} training sequences (up to {max_len} tokens), {c['rejected']} rejected"
        )

    def stats(self, dataset: Path, report: Path):
        stats = _need("stats.compute", "bptdata stats is not in this version")
        reporting = _need("stats.report", "the stats HTML report is not in this version")
        index = reporting.write_report(
            stats.compute_stats(dataset, samples=12, seed=self.seed), report
        )
        return report, f"report {index}"

    def train(self, steps: int):
        train = _need("train.loop", "training needs the train extra: pip install 'bptdata[train]'")
        log = lambda s: self.say(f"  {s}")  # noqa: E731
        r = train.train(
            self.train_dir,
            self.run_dir,
            config=_demo_config(),
            max_steps=steps,
            device="cpu",
            log=log,
        )
        losses = r["losses"]
        first, last = (losses[0], losses[-1]) if losses else (float("nan"), float("nan"))
        return self.run_dir, f"{r['step']} steps, loss {first:.2f} -> {last:.2f}, {r['checkpoint']}"

    def sample(self, n: int, max_tokens: int | None):
        hint = "sampling needs the train extra: pip install 'bptdata[train]'"
        sampling = _need("train.sampler", hint)
        inputs = [self.corpus_dir / p for p in self.generated.artist[:n]]
        rows = sampling.sample(
            self.run_dir,
            inputs,
            self.samples_dir,
            seed=self.seed,
            max_tokens=max_tokens,
            log=lambda s: self.say(f"  {s}"),
        )
        ok = [r for r in rows if r.get("output")]
        faces = ", ".join(str(r.get("faces")) for r in ok)
        return self.samples_dir, f"{len(ok)} of {len(rows)} sampled meshes decoded (faces: {faces})"

    def eval(self, n: int):
        evaluate = _need("train.eval", "bptdata eval is not in this version")
        ref = self.out / "samples-reference"
        ref.mkdir(exist_ok=True)
        for p in self.generated.artist[:n]:
            src = self.corpus_dir / p
            (ref / src.name).write_bytes(src.read_bytes())
        res = evaluate.evaluate(self.samples_dir, ref)
        (self.out / "eval.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
        return self.out / "eval.json", _eval_summary(res)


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
