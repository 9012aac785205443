"""The release architecture against the authors' fixtures (``../shared/release``): strict loads,
context, logits, loss, the cached greedy continuation, the DeepSpeed pickle, the full key set."""

from __future__ import annotations

import pickle
import sys

import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # CI's 2 shared cores: two torch threads contend

from bptdata.train.decoding import generate  # noqa: E402
from bptdata.train.release import ReleaseConfig, ReleaseModel  # noqa: E402
from bptdata.train.release_io import ReleaseFileError, load_release, read_release  # noqa: E402

from ..conftest import SHARED  # noqa: E402

RELEASE = SHARED / "release"


def need_release():
    """Skip the calling test when ../shared/release (the authors' fixtures) is absent."""
    if not (RELEASE / "small-io.pt").exists():
        pytest.skip("../shared/release is absent: release parity tests skipped")


@pytest.fixture(scope="module")
def small():
    need_release()
    return load_release(RELEASE / "small.pt", log=lambda s: None)


@pytest.fixture(scope="module")
def io():
    need_release()
    return torch.load(RELEASE / "small-io.pt", weights_only=True)


def test_small_loads_strictly_with_its_sizes(small):
    raw = torch.load(RELEASE / "small.pt", weights_only=True)
    cfg, want = small.config, raw["config"]
    assert (cfg.dim, cfg.depth, cfg.heads, cfg.dim_head) == (64, 2, 4, 64)
    assert (cfg.enc_width, cfg.enc_heads, cfg.enc_latents, cfg.enc_layers) == (48, 4, 16, 2)
    assert (cfg.cond_dim, cfg.max_seq_len, cfg.num_freqs) == (want["cond_dim_out"], 160, 8)
    sd = small.state_dict()
    assert sd.keys() == raw["model"].keys()
    assert all(torch.equal(sd[k], v) for k, v in raw["model"].items())


def test_context_logits_and_loss_match_the_fixture(small, io):
    with torch.no_grad():
        ctx = small.encode_points(io["points"])
        logits = small(io["points"], io["codes"])
        loss = small.loss(io["points"], io["codes"])
    assert ctx.shape == io["context"].shape == (2, 17, 96)
    assert (ctx - io["context"]).abs().max() < 1e-5
    assert logits.shape == (2, 61, 5121)
    assert (logits - io["logits"]).abs().max() < 1e-5  # row 1 is padded from 37 codes on
    assert abs(loss.item() - io["loss"].item()) < 1e-5


def test_loss_scores_the_authors_pad_column(small, io):
    # the authors pad the appended target column with 0: shorter rows also score block 0
    with torch.no_grad():
        clean = small(io["points"], io["codes"], return_loss=True, authors_pad=False)
    assert abs(clean.item() - io["loss"].item()) > 1e-3


def test_padding_and_batch_do_not_change_a_row(small, io):
    with torch.no_grad():
        alone = small(io["points"][1:], io["codes"][1:, :37])
    assert (alone - io["logits"][1:, :38]).abs().max() < 1e-5


def test_greedy_continuation_with_the_kv_cache(small, io):
    prompt, want = io["greedy_prompt"], io["greedy"]
    calls = []
    step = small.step

    def counting_step(codes, ctx, cache):
        calls.append(codes.shape[1])
        return step(codes, ctx, cache)

    small.step = counting_step
    try:
        out = generate(small, io["points"][:1], 40, temperature=0, grammar=False, prompt=prompt)
    finally:
        del small.step
    assert out[0].tolist() == want[0].tolist()
    assert calls[0] == 10 and set(calls[1:]) == {1}  # a prefill, then one code per step


def test_cross_attention_context_is_computed_once(small, io):
    cache = small.new_cache(1, 12)
    ctx = small.encode_points(io["points"][:1])
    small.step(io["greedy_prompt"][:, :3], ctx, cache)
    kv = [c[0].data_ptr() for c in cache.cross]
    small.step(io["greedy_prompt"][:, 3:4], ctx, cache)
    assert [c[0].data_ptr() for c in cache.cross] == kv  # kept, not recomputed per step
    assert cache.cross[0][0].shape == (1, 4, 4 + 17, 64)  # memory slots + the context


def test_deepspeed_pickle_loads_safely():
    need_release()
    with pytest.raises(pickle.UnpicklingError):
        torch.load(RELEASE / "small-ds.pt", weights_only=True)  # refused as it is
    heads = torch.load(RELEASE / "small.pt", weights_only=True)["config"]["enc_heads"]
    lines = []
    m = load_release(RELEASE / "small-ds.pt", enc_heads=heads, log=lines.append)
    assert next(m.parameters()).dtype == torch.bfloat16
    assert len(lines) == 1 and "1.2M parameters" in lines[0] and "bfloat16" in lines[0]
    io = torch.load(RELEASE / "small-io.pt", weights_only=True)
    want = torch.load(RELEASE / "small-ds-io.pt", weights_only=True)["logits"]
    with torch.no_grad():
        logits = m.float()(io["points"], io["codes"])
    assert (logits - want).abs().max() < 1e-5
    with pytest.raises(ReleaseFileError, match="enc_heads"):
        load_release(RELEASE / "small-ds.pt", log=lambda s: None)  # width 48, no config


class Opaque:
    """Any class but the DeepSpeed ones."""


class Payload:
    def __reduce__(self):
        return (print, ("pwned",))


def test_other_classes_are_refused_by_name(tmp_path):
    bad = tmp_path / "bad.pt"
    torch.save({"model": {"w": torch.zeros(1)}, "x": Opaque()}, bad)
    with pytest.raises(ReleaseFileError, match=r"the class [\w.]*test_release\.Opaque"):
        read_release(bad)
    evil = tmp_path / "evil.pt"
    torch.save({"model": {"w": torch.zeros(1)}, "x": Payload()}, evil)
    with pytest.raises(ReleaseFileError, match=r"the class print\b"):
        read_release(evil)


def test_wrong_keys_or_shapes_are_refused(tmp_path, small):
    sd = small.state_dict()
    sd.pop("decoder.final_norm.bias")
    torch.save(sd, tmp_path / "bare.pt")  # a bare state_dict is accepted: this one misses a key
    with pytest.raises(ReleaseFileError, match="1 missing: decoder.final_norm.bias"):
        load_release(tmp_path / "bare.pt", enc_heads=4, log=lambda s: None)
    sd = small.state_dict()
    sd["to_logits.bias"] = torch.zeros(5120)
    torch.save({"model": sd, "config": {"enc_heads": 4}}, tmp_path / "shape.pt")
    with pytest.raises(ReleaseFileError, match="wrong shape: to_logits.bias"):
        load_release(tmp_path / "shape.pt", log=lambda s: None)


def test_full_size_model_has_the_released_keys_and_shapes():
    need_release()
    want = {}
    for line in (RELEASE / "full-keys.tsv").read_text().splitlines()[1:]:
        key, shape = line.split("\t")
        want[key] = tuple(int(d) for d in shape.split("x"))
    with torch.device("meta"):
        model = ReleaseModel(ReleaseConfig())
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == want and len(got) == 802
    assert model.num_params() == 711_445_122
    assert ReleaseConfig.from_state_dict(model.state_dict()) == ReleaseConfig()


def test_import_bptdata_imports_no_torch():
    import subprocess

    code = "import sys, bptdata; assert 'torch' not in sys.modules; bptdata.load_release"
    code += "; assert 'torch' in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
