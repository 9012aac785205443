"""Checks a training run makes before it builds or writes anything, and its stop signals.

The device asked for, the memory the model needs on it, the run folder (a fresh run never
mixes into another's), the log a resume continues, and Ctrl-C / SIGTERM, which end a run within
the step they arrive in, with a checkpoint of the last complete step.
"""

from __future__ import annotations

import json
import signal
import threading
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import torch
import torch.distributed as dist

from ..dataset.write import write_bytes_atomic
from .checkpoint import build_model
from .config import TrainConfig
from .model import NUM_IDS


class TrainInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT or SIGTERM after saving a checkpoint; ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


#: files that mark a folder as holding a training run
RUN_MARKERS = ("config.json", "log.jsonl", "meta_*.json", "model_*.pt")


def refuse_run_folder(out: Path) -> None:
    """Refuse a fresh run into a folder that holds a run (its log and checkpoints would mix
    with the new run's, and ``sample`` would pick the old run's latest checkpoint)."""
    if not out.is_dir():
        if out.exists():
            raise ValueError(f"{out}: exists and is not a folder; give a new --out")
        return
    for pattern in RUN_MARKERS:
        found = sorted(out.glob(pattern))
        if found:
            raise ValueError(
                f"{out}: holds a training run ({found[0].name}); continue it with --resume, "
                "or give a new --out"
            )


def trim_log(path: Path, step: int) -> None:
    """Keep the lines of ``log.jsonl`` up to ``step``: a resume from ``step`` logs the later
    steps again, so the log stays one run whose steps never go back."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= step:
                keep.append(line)
        except (ValueError, KeyError, TypeError):
            continue  # a torn last line of a killed run
    write_bytes_atomic("".join(line + "\n" for line in keep).encode(), path)


def pick_device(device: str | None, local_rank: int = 0) -> torch.device:
    """The torch device of a run: ``device`` checked, or this rank's GPU, else the CPU."""
    if device is None:
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as exc:
        raise ValueError(f"--device {device}: not a torch device ({exc})") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: no CUDA GPU is visible here; use --device cpu")
        if dev.index is None:
            dev = torch.device("cuda", local_rank)
        if dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"--device {device}: this machine has {torch.cuda.device_count()} GPU(s)"
            )
    elif dev.type != "cpu" and dev.type != "mps":
        raise ValueError(f"--device {device}: use cpu or cuda[:N]")
    return dev


def estimate_memory(mcfg, tcfg: TrainConfig, bf16: bool) -> tuple[int, int]:
    """(parameters, bytes a training step needs): a rough upper figure, to refuse a model that
    cannot fit before anything is allocated.

    Weights, gradients and AdamW's two moments in fp32 (16 bytes a parameter), plus
    activations of one batch of ``batch_tokens`` tokens: about 34 values of ``n_embd`` per
    token and layer (Korthikanti et al. 2022), in 2 bytes under bf16 else 4, one layer's worth
    when gradient checkpointing; and the logits with their gradient, in fp32.
    """
    with torch.device("meta"):  # shapes only: no memory
        params = build_model(mcfg).num_params()
    width = 2 if bf16 else 4
    # bptdata's sizes, or the release architecture's (depth blocks of width dim)
    depth = getattr(mcfg, "n_layer", None) or getattr(mcfg, "depth", 1)
    embd = getattr(mcfg, "n_embd", None) or getattr(mcfg, "dim", 0)
    layers = 1 if mcfg.grad_checkpoint else depth
    act = tcfg.batch_tokens * embd * 34 * width * layers
    logits = tcfg.batch_tokens * getattr(mcfg, "vocab_out", NUM_IDS) * 4 * 2
    return params, 16 * params + act + logits


def _device_memory(dev: torch.device) -> int | None:
    """Bytes of memory on the device (the GPU's total; on the CPU the available RAM)."""
    if dev.type == "cuda":
        return torch.cuda.get_device_properties(dev).total_memory
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


#: parameters above which a CPU run is warned that a step takes minutes
CPU_PARAMS_WARN = 20_000_000


def fitting_settings(mcfg, tcfg: TrainConfig, bf16: bool, have: int) -> str:
    """The settings under which the estimate of :func:`estimate_memory` fits ``have`` bytes:
    a lower ``batch_tokens``, gradient checkpointing, else a smaller config."""
    _, fixed = estimate_memory(mcfg, replace(tcfg, batch_tokens=0), bf16)
    _, need = estimate_memory(mcfg, tcfg, bf16)
    per_token = (need - fixed) / tcfg.batch_tokens
    ways = []
    fit = int((0.9 * have - fixed) / per_token) // 256 * 256
    if fit >= 256:
        ways.append(f"[train] batch_tokens = {fit} (a batch then holds rows up to that length)")
    if not mcfg.grad_checkpoint:
        _, ckpt = estimate_memory(replace(mcfg, grad_checkpoint=True), tcfg, bf16)
        if ckpt < have:
            ways.append(f"[model] grad_checkpoint = true (about {ckpt / 2**30:.1f} GiB)")
    ways.append("a smaller config (--config tiny)" if not ways else "a smaller config")
    return "; or ".join(ways)


def check_memory(
    mcfg,
    tcfg: TrainConfig,
    dev: torch.device,
    bf16: bool,
    say,
    available: int | None = None,
    force: bool = False,
) -> int:
    """Refuse a run whose estimate (:func:`estimate_memory`) exceeds the device's memory (the
    GPU's, or the RAM available on the CPU) before anything is allocated, naming the figure and
    the settings that would fit; with ``force`` only warn. Warn of a big model on the CPU
    (minutes a step). Returns the estimate in bytes."""
    params, need = estimate_memory(mcfg, tcfg, bf16)
    have = _device_memory(dev) if available is None else available
    figure = f"{params / 1e6:.1f}M parameters, about {need / 2**30:.1f} GiB a step"
    if have is not None and need > have:
        what = f"the model needs {figure}; {dev} has {have / 2**30:.1f} GiB"
        if not force:
            fit = fitting_settings(mcfg, tcfg, bf16, have)
            raise ValueError(f"{what}: set {fit}; or --force to try anyway")
        say(f"WARNING: {what}; trying anyway (--force): the run may be killed")
    elif dev.type == "cpu" and params > CPU_PARAMS_WARN:
        say(
            f"WARNING: {figure} on the CPU: steps take minutes; train on a GPU or use --config tiny"
        )
    return need


class StepAbandoned(Exception):
    """The first Ctrl-C or SIGTERM arrived inside a step: the step's work is dropped."""


class StopSignals:
    """Within the ``with`` block, SIGINT and SIGTERM ask the run to stop: inside the part of a
    step marked :meth:`abandonable` (fetch, forward, backward) at once, by raising
    :class:`StepAbandoned`; elsewhere at the end of the step. A second signal raises
    :class:`TrainInterrupted` at once. ``agreed`` tells every rank together.

    Under DDP nothing is abandoned (a rank leaving a collective would hang the others).
    """

    def __init__(self, world: int = 1):
        self.signum: int | None = None
        self._previous: dict = {}
        self._in_step = False
        self._can_abandon = world == 1

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise TrainInterrupted(signum)  # a second Ctrl-C: no waiting for anything
        self.signum = signum
        if self._in_step:
            self._in_step = False
            raise StepAbandoned(signum)

    @contextmanager
    def abandonable(self):
        """A part of a step that a stop signal may cut short (no state changes in it)."""
        self._in_step = self._can_abandon and self.signum is None
        try:
            yield
        finally:
            self._in_step = False

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, prev in self._previous.items():
            signal.signal(sig, prev)
        self._previous.clear()
        return False

    def agreed(self, dev: torch.device, world: int) -> bool:
        """Whether any rank was asked to stop (an all-reduce under DDP, so all stop at once)."""
        if world == 1:
            return self.signum is not None
        flag = torch.tensor([0 if self.signum is None else self.signum], device=dev)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        if flag.item() and self.signum is None:
            self.signum = int(flag.item())
        return bool(flag.item())

    def reraise(self) -> None:
        raise TrainInterrupted(self.signum or signal.SIGINT)
