"""The trainer with little data, a short run, too little memory and a stop in a slow step."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from torch.utils.data import DataLoader, IterableDataset  # noqa: E402

from bptdata.dataset import DatasetError  # noqa: E402
from bptdata.train.checkpoint import checkpoint_steps  # noqa: E402
from bptdata.train.config import load_config  # noqa: E402
from bptdata.train.guard import check_memory  # noqa: E402
from bptdata.train.loop import train  # noqa: E402
from bptdata.train.setup import loader_workers, worker_error  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # train_helpers
from train_helpers import (  # noqa: E402
    make_train_dataset,
    one_torch_thread,
    small_meshes,
    tiny_config,
    write_toml,
)

one_torch_thread()


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    """Three rows in one row group of one shard: fewer rows than loader workers."""
    out = tmp_path_factory.mktemp("three")
    meshes = dict(list(sorted(small_meshes().items()))[:3])
    return make_train_dataset(out, meshes, num_points=300, shards=1, row_group_size=64)


def test_fewer_rows_than_workers_trains_with_fewer_workers(three, tmp_path):
    lines = []
    r = train(three, tmp_path / "run", tiny_config(max_steps=3), workers=4, log=lines.append)
    assert r["step"] == 3 and len(r["losses"]) == 3
    assert any("3 loader worker(s), not 4" in line for line in lines), lines
    meta = json.loads((tmp_path / "run" / "meta_000003.json").read_text())
    assert meta["num_workers"] == 3
    assert loader_workers(4, 1, 1) == 0 and loader_workers(2, 100, 4) == 2
    assert loader_workers(8, 9, 2) == 4  # 2 ranks x 4 workers: 8 readers for 9 rows


class _Failing(IterableDataset):
    def __iter__(self):
        raise DatasetError("data/shard-00003.parquet: truncated or damaged (ArrowInvalid)")


def test_a_worker_failure_is_one_line_naming_the_shard():
    with pytest.raises(Exception) as caught:
        next(iter(DataLoader(_Failing(), batch_size=None, num_workers=1)))
    assert "Traceback" in str(caught.value)  # what torch gives: the worker's traceback
    exc = worker_error(caught.value)
    assert isinstance(exc, DatasetError) and "\n" not in str(exc)
    assert str(exc).endswith("data/shard-00003.parquet: truncated or damaged (ArrowInvalid)")


def test_a_run_that_ends_inside_its_warmup_says_so(three, tmp_path):
    lines = []
    train(three, tmp_path / "run", tiny_config(max_steps=2, warmup_steps=50), log=lines.append)
    warn = [line for line in lines if "inside its 50-step warmup" in line]
    assert warn and "warmup_steps below max_steps" in warn[0]


def test_memory_over_the_machine_is_refused_with_settings_that_fit(three, tmp_path):
    model, tcfg = load_config("paper")
    with pytest.raises(ValueError) as exc:
        check_memory(model, tcfg, torch.device("cpu"), False, print, available=24 << 30)
    text = str(exc.value)
    assert "GiB a step; cpu has 24.0 GiB" in text and "--force" in text
    assert "[train] batch_tokens = " in text and "grad_checkpoint = true" in text
    fit = int(text.split("batch_tokens = ")[1].split()[0])
    smaller = type(tcfg)(**{**tcfg.__dict__, "batch_tokens": fit})
    check_memory(model, smaller, torch.device("cpu"), False, lambda s: None, available=24 << 30)
    said = []
    check_memory(model, tcfg, torch.device("cpu"), False, said.append, 24 << 30, force=True)
    assert said[0].startswith("WARNING:") and "--force" in said[0]
    # refused before the run folder exists: through train() with a config too big for the RAM
    big = tiny_config(batch_tokens=1 << 40)
    with pytest.raises(ValueError, match="--force to try anyway"):
        train(three, tmp_path / "big", big, log=lambda s: None)
    assert not (tmp_path / "big").exists()


_SLOW_STEP = textwrap.dedent(
    """
    import sys, time
    import torch
    import bptdata.train.model as m

    real, calls = m.MeshTransformer.forward, [0]

    def slow(self, *a, **k):  # from the second training step on: a minute of small ops
        if self.training:
            calls[0] += 1
            if calls[0] >= 2 and SLOW:
                open(MARK, "w").close()
                x, t = torch.zeros(256), time.time()
                while time.time() - t < 60:
                    x = x + 1
        return real(self, *a, **k)

    m.MeshTransformer.forward = slow
    MARK, SLOW = sys.argv[1], sys.argv[2] == "slow"
    sys.argv = ["bptdata"] + sys.argv[3:]
    from bptdata.cli import main
    main()
    """
)


@pytest.mark.slow
def test_ctrl_c_in_a_slow_step_returns_within_seconds_and_resume_goes_on(three, tmp_path):
    cfg = tiny_config(max_steps=4, log_every=1)
    path = write_toml(tmp_path / "cfg.toml", cfg)
    run, mark = tmp_path / "run", tmp_path / "in-step-2"
    args = ["train", str(three), "--out", str(run), "--config", str(path)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_STEP, str(mark), "slow", *args],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    deadline = time.time() + 120
    while not mark.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert mark.exists(), proc.stderr.read() if proc.poll() is not None else "never in step 2"
    time.sleep(0.5)  # well inside the minute-long step
    t0 = time.time()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    took = time.time() - t0
    assert proc.returncode == 130, err
    assert took < 5, f"took {took:.1f} s to stop"
    assert "stopped at step 1" in err and "Traceback" not in err
    assert checkpoint_steps(run) == [1]
    more = subprocess.run(
        [sys.executable, "-c", _SLOW_STEP, str(mark), "fast", *args, "--resume"],
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
    )
    assert more.returncode == 0, more.stderr
    assert f"resumed {run} at step 1" in more.stderr
    steps = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]


@pytest.mark.slow
def test_a_second_ctrl_c_exits_at_once(three, tmp_path):
    # the first signal abandons the step and starts the save; a second one during the save
    # (held open here by a slow write) ends the process without waiting for it
    cfg = tiny_config(max_steps=4, log_every=1)
    path = write_toml(tmp_path / "cfg.toml", cfg)
    run, mark = tmp_path / "run", tmp_path / "mark"
    script = _SLOW_STEP.replace(
        "m.MeshTransformer.forward = slow",
        "m.MeshTransformer.forward = slow\n"
        "import bptdata.train.checkpoint as ck\n"
        "real_save = ck.save_atomic\n"
        "def slow_save(obj, p):\n"
        "    if calls[0] >= 2:\n"
        "        open(MARK + '.save', 'w').close()\n"
        "        time.sleep(60)\n"
        "    real_save(obj, p)\n"
        "ck.save_atomic = slow_save",
    )
    args = ["train", str(three), "--out", str(run), "--config", str(path)]
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(mark), "slow", *args],
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    saving = Path(str(mark) + ".save")
    deadline = time.time() + 120
    while not mark.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    while not saving.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert saving.exists(), "the first Ctrl-C did not start the save"
    t0 = time.time()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert time.time() - t0 < 5 and proc.returncode == 130, err
