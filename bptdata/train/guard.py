"""Checks a training run makes before it builds or writes anything, and its stop signals.

The device asked for, the memory the model needs on it, the run folder (a fresh run never
mixes into another's), the log a resume continues, and Ctrl-C / SIGTERM, which end a run at a
step boundary with a checkpoint instead of losing the steps since the last one.
"""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path

import torch
import torch.distributed as dist

from ..dataset.write import write_bytes_atomic
from .config import TrainConfig
from .model import NUM_IDS, ModelConfig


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


def estimate_memory(mcfg: ModelConfig, tcfg: TrainConfig, bf16: bool) -> tuple[int, int]:
    """(parameters, bytes a training step needs): a rough upper figure, to refuse a model that
    cannot fit before anything is allocated.

    Weights, gradients and AdamW's two moments in fp32 (16 bytes a parameter), plus
    activations of one batch of ``batch_tokens`` tokens: about 34 values of ``n_embd`` per
    token and layer (Korthikanti et al. 2022), in 2 bytes under bf16 else 4, one layer's worth
    when gradient checkpointing; and the logits with their gradient, in fp32.
    """
    from .checkpoint import build_model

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


def check_memory(mcfg: ModelConfig, tcfg: TrainConfig, dev: torch.device, bf16: bool, say,
                 available: int | None = None) -> int:  # fmt: skip
    """Refuse a run whose model cannot fit the GPU's memory, with the figure; on the CPU warn
    (a big model there grows to tens of GB and takes minutes a step). Returns the estimate."""
    params, need = estimate_memory(mcfg, tcfg, bf16)
    have = _device_memory(dev) if available is None else available
    figure = f"{params / 1e6:.1f}M parameters, about {need / 2**30:.1f} GiB a step"
    if dev.type == "cuda" and have is not None and need > have:
        raise ValueError(
            f"the model needs {figure}; {dev} has {have / 2**30:.1f} GiB: lower "
            "[train] batch_tokens, set [model] grad_checkpoint = true, or pick a smaller config"
        )
    if dev.type == "cpu":
        if have is not None and need > have:
            say(
                f"WARNING: the model needs {figure}, more than the {have / 2**30:.1f} GiB of "
                "memory available: this run will likely be killed; train on a GPU or use "
                "--config tiny"
            )
        elif params > CPU_PARAMS_WARN:
            say(
                f"WARNING: {figure} on the CPU: steps take minutes; train on a GPU or use "
                "--config tiny"
            )
    return need


class StopSignals:
    """Within the ``with`` block, SIGINT and SIGTERM ask the run to stop at the end of the
    step (a second one stops it at once); ``agreed`` tells every rank together."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise TrainInterrupted(signum)  # a second Ctrl-C: no waiting for the step
        self.signum = signum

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
