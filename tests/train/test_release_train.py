"""The release architecture in bptdata's commands: grammar-masked sampling of ``small.pt``,
fine-tuning it with ``--init`` (loss, resume, samples), and the export round trip."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from bptdata.cli import main  # noqa: E402
from bptdata.codec import MalformedTokens, decode  # noqa: E402
from bptdata.train.checkpoint import load_checkpoint  # noqa: E402
from bptdata.train.decoding import generate  # noqa: E402
from bptdata.train.export import export_release  # noqa: E402
from bptdata.train.loop import train  # noqa: E402
from bptdata.train.release_io import load_release  # noqa: E402
from bptdata.train.sampler import sample  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # train_helpers
import train_helpers as th  # noqa: E402

from .test_release import RELEASE, need_release  # noqa: E402
from .toy_release import toy_release_file  # noqa: E402

th.one_torch_thread()
small_meshes, tiny_config, write_meshes = th.small_meshes, th.tiny_config, th.write_meshes


def release_config(**train) -> dict:
    """The release kind (sizes from ``small.pt``) with the tiny test loop's settings."""
    cfg = tiny_config(**train)
    cfg["model"] = {"kind": "release", "num_points": 128}
    return cfg


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return th.make_train_dataset(tmp_path_factory.mktemp("release-data"), small_meshes(), 256)


@pytest.fixture(scope="module")
def finetuned(data, tmp_path_factory):
    """A 12-step fine-tune of small.pt, and the same run cut at 6 steps and resumed."""
    need_release()
    run = tmp_path_factory.mktemp("ft")
    cfg = release_config(max_steps=12, lr=2e-3, warmup_steps=2)
    full = train(data, run / "full", cfg, init=RELEASE / "small.pt", log=lambda s: None)
    cut = train(data, run / "cut", cfg, stop_after=6, init=RELEASE / "small.pt", log=lambda s: None)
    rest = train(data, run / "cut", cfg, resume=True, init=RELEASE / "small.pt", log=lambda s: None)
    return run, full, cut, rest


def _decodes(tokens) -> bool:
    try:
        decode(np.asarray(tokens))
    except MalformedTokens:
        return False
    return True


def test_200_masked_samples_of_random_weights_all_decode():
    need_release()
    model = load_release(RELEASE / "small.pt", log=lambda s: None)
    points = torch.load(RELEASE / "small-io.pt", weights_only=True)["points"]
    pts = points[:1].expand(200, -1, -1)
    masked = generate(model, pts, 80, temperature=0.5, seed=3)
    free = generate(model, pts, 80, temperature=0.5, seed=3, grammar=False)
    assert sum(_decodes(t) for t in masked) == 200
    assert sum(_decodes(t) for t in free) < 20  # the authors' draw: random weights break it
    again = generate(model, pts, 80, temperature=0.5, seed=3)
    assert all(np.array_equal(a, b) for a, b in zip(again, masked))  # seeded
    print(f"unconstrained: {200 - sum(_decodes(t) for t in free)} of 200 do not decode")


def test_finetune_loss_falls_and_resumes(finetuned):
    run, full, cut, rest = finetuned
    losses = full["losses"]
    assert len(losses) == 12 and np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3])
    assert cut["step"] == 6 and rest["step"] == 12
    assert cut["losses"] + rest["losses"] == pytest.approx(losses, rel=1e-4)
    model, meta = load_checkpoint(run / "full")
    assert meta["model"]["kind"] == "release" and meta["init"].endswith("small.pt")
    cfg = release_config(max_steps=12, lr=2e-3, warmup_steps=2)
    cfg["model"].update(
        dim=8,
        depth=1,
        heads=1,
        enc_width=16,
        enc_heads=1,
        enc_latents=2,
        enc_layers=1,
        enc_decoder_layers=1,
        cond_dim=8,
    )
    with pytest.raises(ValueError, match="small.pt: pass it again"):
        train(meta["data"]["path"], run / "full", cfg, resume=True)  # no --init: other sizes
    assert model.config.dim == 64 and model.config.max_seq_len == 160


def test_finetuned_samples_decode(finetuned, tmp_path):
    run = finetuned[0] / "full"
    inputs = write_meshes(tmp_path / "in", dict(list(small_meshes().items())[:3]))
    rows = sample(run, inputs, tmp_path / "out", max_tokens=120, seed=1, log=lambda s: None)
    assert [r["error"] for r in rows] == [None] * 3 and all(r["faces"] > 0 for r in rows)


def test_export_round_trip(finetuned, tmp_path):
    run = finetuned[0] / "full"
    out = export_release(run, tmp_path / "model.pt")
    raw = torch.load(out, weights_only=True)  # tensors and plain containers only
    small = torch.load(RELEASE / "small.pt", weights_only=True)
    assert {k: v.shape for k, v in raw["model"].items()} == {
        k: v.shape for k, v in small["model"].items()
    }
    assert raw["config"] == small["config"]
    back = load_release(out, log=lambda s: None)
    mine, _ = load_checkpoint(run)
    io = torch.load(RELEASE / "small-io.pt", weights_only=True)
    with torch.no_grad():
        want = mine.eval()(io["points"], io["codes"])
        assert torch.equal(back(io["points"], io["codes"]), want)
        assert not torch.allclose(want, io["logits"], atol=1e-3)  # fine-tuning changed it


def test_cli_samples_a_release_file_and_exports(finetuned, tmp_path):
    inputs = write_meshes(tmp_path / "in", dict(list(small_meshes().items())[:2]))
    args = ["sample", str(RELEASE / "small.pt"), "--out", str(tmp_path / "s"), "--seed", "2"]
    args += [a for p in inputs for a in ("--input", str(p))] + ["--max-tokens", "60"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    assert "2 of 2 inputs sampled" in r.output
    r = CliRunner().invoke(main, [*args, "--no-grammar"])
    assert "unconstrained samples did not decode" in r.output
    out = tmp_path / "e.pt"
    r = CliRunner().invoke(
        main, ["export", str(finetuned[0] / "full"), "--format", "release", "--out", str(out)]
    )
    assert r.exit_code == 0 and out.exists(), r.output


def test_export_refuses_a_bptdata_run(data, tmp_path):
    train(data, tmp_path / "run", tiny_config(max_steps=1), log=lambda s: None)
    with pytest.raises(ValueError, match="bptdata-architecture run"):
        export_release(tmp_path / "run", tmp_path / "x.pt")
    release_file = toy_release_file(tmp_path / "toy.pt")  # no ../shared needed
    with pytest.raises(ValueError, match="--config release"):
        train(data, tmp_path / "r2", tiny_config(max_steps=1), init=release_file)
    more = train(
        data, tmp_path / "r3", tiny_config(max_steps=1), init=tmp_path / "run", log=lambda s: None
    )
    assert more["step"] == 1
