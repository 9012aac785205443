"""The trainer never silently drops or mixes work: rows counted, run folders kept apart,
Ctrl-C saved, configs from a named base, bad devices, datasets and checkpoints refused."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import fields
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from bptdata.config_table import ConfigError  # noqa: E402
from bptdata.dataset import DatasetError, iter_records  # noqa: E402
from bptdata.train.checkpoint import CheckpointError, load_checkpoint  # noqa: E402
from bptdata.train.config import CONFIG_DIR, TrainConfig, load_config  # noqa: E402
from bptdata.train.guard import check_memory, pick_device  # noqa: E402
from bptdata.train.loop import train  # noqa: E402
from bptdata.train.model import ModelConfig  # noqa: E402
from bptdata.train.release import ReleaseConfig  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # train_helpers
from train_helpers import (  # noqa: E402
    make_train_dataset,
    one_torch_thread,
    small_meshes,
    tiny_config,
    write_toml,
)

one_torch_thread()
QUIET = {"log": lambda s: None}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("guard-data")
    return make_train_dataset(out, small_meshes(), num_points=300, shards=2, row_group_size=2)


def _log_steps(run: Path) -> list[int]:
    return [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]


def test_rows_longer_than_the_context_are_counted_printed_and_stored(data, tmp_path):
    lengths = sorted(len(r["tokens"]) for r in iter_records(data, columns=["tokens"]))
    block = lengths[5] + 2  # rows 0..5 fit, the two longest do not
    cfg = tiny_config(max_steps=1)
    cfg["model"]["block_size"] = block
    lines = []
    train(data, tmp_path / "run", cfg, log=lines.append)
    text = "\n".join(lines)
    assert "train: 6 of 8 rows used, 2 skipped as longer than the context" in text
    assert f"--max-len {block - 2}" in text and f"block_size is at least {lengths[-1] + 2}" in text
    meta = json.loads((tmp_path / "run" / "meta_000001.json").read_text())
    rows = meta["data"]["rows"]
    assert rows["train"] == {
        "rows": 8,
        "groups": 8,  # no group column: each row is its own
        "used": 6,
        "too_long": 2,
        "longest": lengths[-1],
    }
    assert rows["fit_max_len"] == block - 2 and rows["split_by"] == "uid"
    assert "split by uid (val_fraction 0): train 8 rows in 8 groups, val 0 rows" in text


def test_a_run_that_skips_most_rows_says_so_loudly(data, tmp_path):
    lengths = sorted(len(r["tokens"]) for r in iter_records(data, columns=["tokens"]))
    cfg = tiny_config(max_steps=1)
    cfg["model"]["block_size"] = lengths[1] + 2  # 2 of 8 fit
    lines = []
    train(data, tmp_path / "run", cfg, log=lines.append)
    assert any(line.startswith("WARNING: this run skips most training rows") for line in lines)
    cfg["model"]["block_size"] = lengths[0] + 1  # none fits: refused before writing
    with pytest.raises(DatasetError, match="none of its 8 training rows fits"):
        train(data, tmp_path / "none", cfg, **QUIET)
    assert not (tmp_path / "none").exists()


def test_a_fresh_run_into_a_run_folder_is_refused(data, tmp_path):
    run = tmp_path / "run"
    train(data, run, tiny_config(max_steps=3), **QUIET)
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    with pytest.raises(ValueError, match="holds a training run .*--resume"):
        train(data, run, tiny_config(max_steps=2), **QUIET)
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert _log_steps(run) == [1, 2, 3]
    train(data, run, tiny_config(max_steps=5), resume=True, **QUIET)
    assert _log_steps(run) == [1, 2, 3, 4, 5]


def test_resume_drops_log_lines_after_the_checkpoint(data, tmp_path):
    run = tmp_path / "run"
    train(data, run, tiny_config(max_steps=4, ckpt_every=2), **QUIET)
    for name in ("model", "state", "meta"):  # as if killed before step 4's checkpoint
        next(run.glob(f"{name}_000004*")).unlink()
    train(data, run, tiny_config(max_steps=5, ckpt_every=2), resume=True, **QUIET)
    assert _log_steps(run) == [1, 2, 3, 4, 5]


@pytest.mark.slow
@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_saves_a_checkpoint_and_resume_continues_it(data, tmp_path, sig, code):
    cfg = tiny_config(max_steps=100000, log_every=1, ckpt_every=100000)
    path = write_toml(tmp_path / "cfg.toml", cfg)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "bptdata.cli", "train", str(data), "--out", str(run)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [*cmd, "--config", str(path)], stderr=subprocess.PIPE, text=True, env=env
    )
    deadline = time.time() + 240
    while time.time() < deadline:
        if (run / "log.jsonl").exists() and len(_log_steps(run)) >= 3:
            break
        time.sleep(0.2)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert "--resume" in err and "Traceback" not in err
    steps = _log_steps(run)
    stopped = steps[-1]
    assert steps == list(range(1, stopped + 1)) and stopped >= 3
    assert load_checkpoint(run)[1]["step"] == stopped  # saved at the step it stopped at
    more = subprocess.run(
        [*cmd, "--config", str(path), "--resume", "--max-steps", str(stopped + 2)],
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
    )
    assert more.returncode == 0, more.stderr
    assert f"resumed {run} at step {stopped}" in more.stderr
    assert _log_steps(run) == list(range(1, stopped + 3))  # one run, never restarting


def test_a_config_names_its_base(tmp_path):
    lonely = tmp_path / "lr.toml"
    lonely.write_text("[train]\nlr = 3e-4\n")
    with pytest.raises(ValueError, match='names no base; start it with base = "tiny"'):
        load_config(lonely)
    based = tmp_path / "based.toml"
    based.write_text('base = "paper"\n[train]\nlr = 3e-4\n')
    model, tcfg = load_config(based)
    paper_model, paper_train = load_config("paper")
    assert model == paper_model and tcfg.lr == 3e-4 and tcfg.warmup_steps == 2000
    with pytest.raises(ValueError, match="not a bundled config"):
        load_config({"base": "huge"})
    with pytest.raises(ValueError, match="names no base"):
        load_config({"train": {"lr": 1e-3}})


@pytest.mark.parametrize("name", sorted(p.stem for p in CONFIG_DIR.glob("*.toml")))
def test_bundled_configs_set_every_field(name):
    d = tomllib.loads((CONFIG_DIR / f"{name}.toml").read_text())
    model = ReleaseConfig if d["model"].get("kind") == "release" else ModelConfig
    for table, cls in (("model", model), ("train", TrainConfig)):
        missing = {f.name for f in fields(cls)} - set(d[table])
        assert not missing, f"{name}.toml [{table}] leaves {sorted(missing)} to the defaults"


def test_readme_chain_trains_on_every_row_it_tokenized():
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    max_len = int(re.search(r"bptdata tokenize .*--max-len (\d+)", readme).group(1))
    config = re.search(r"bptdata train .*--config (\w+)", readme).group(1)
    model, _ = load_config(config)
    assert max_len + 2 <= model.block_size, (max_len, config, model.block_size)


def test_a_meshes_dataset_is_refused_before_anything_is_written(tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "manifest.json").write_text(json.dumps({"kind": "meshes", "shards": []}))
    with pytest.raises(DatasetError, match="a meshes dataset, not a training dataset; tokenize"):
        train(meshes, tmp_path / "run", tiny_config(), **QUIET)
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_cuda_without_a_gpu_is_one_clear_error():
    with pytest.raises(ValueError, match="--device cuda: no CUDA GPU is visible here"):
        pick_device("cuda")
    with pytest.raises(ValueError, match="not a torch device"):
        pick_device("gpu0")
    assert pick_device("cpu").type == "cpu"


def test_a_model_too_big_for_the_gpu_is_refused_with_the_figure():
    model, tcfg = load_config("paper")
    with pytest.raises(
        ValueError, match=r"needs \d+\.\dM parameters, about [\d.]+ GiB .* has 8\.0"
    ):
        check_memory(model, tcfg, torch.device("cuda", 0), True, print, available=8 << 30)
    said = []
    check_memory(model, tcfg, torch.device("cpu"), False, said.append, available=1 << 40)
    assert said and said[0].startswith("WARNING:") and "on the CPU" in said[0]
    tiny, ttcfg = load_config("tiny")
    said.clear()
    check_memory(tiny, ttcfg, torch.device("cpu"), False, said.append, available=1 << 40)
    assert not said


def test_a_truncated_checkpoint_is_named(data, tmp_path):
    train(data, tmp_path, tiny_config(max_steps=1), **QUIET)
    weights = tmp_path / "model_000001.pt"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=r"model_000001\.pt: truncated or damaged"):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize(
    "table, match",
    [
        ('[train]\nlr = "x"\n', r"\[train\] lr must be a number"),
        ("[train]\nlr = 0\n", r"\[train\] lr must be > 0"),
        ("[train]\nwarmup_steps = 1.5\n", r"warmup_steps must be a whole number"),
        ('[train]\nprecision = "fp16"\n', r'precision must be "auto" or "bf16" or "fp32"'),
        ("[train]\nscale_low = 1.2\nscale_high = 1.1\n", "scale_low .* is above scale_high"),
        ("[model]\nn_layer = 0\n", r"\[model\] n_layer must be >= 1"),
        ("[model]\ndropout = 1.0\n", r"\[model\] dropout must be >= 0 and < 1"),
    ],
)
def test_a_training_config_is_typed_and_range_checked(tmp_path, table, match):
    path = tmp_path / "bad.toml"
    path.write_text('base = "tiny"\n' + table)
    with pytest.raises(ConfigError, match=match) as exc:
        load_config(path)
    assert str(path) in str(exc.value)
