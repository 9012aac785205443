"""The model: shapes, the KV cache against a full forward, padding, the bundled configs."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # CI's 2 shared cores: two torch threads contend

from bptdata.train.config import load_config  # noqa: E402
from bptdata.train.model import BOS, EOS, IGNORE, PAD, MeshTransformer, ModelConfig  # noqa: E402

SMALL = ModelConfig(
    n_layer=2,
    n_head=2,
    n_embd=32,
    block_size=64,
    num_points=64,
    num_latents=8,
    enc_dim=16,
    enc_heads=2,
    fourier_freqs=3,
)


def _batch(B=2, T=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, 5120, (B, T), generator=g)
    idx[:, 0] = BOS
    points = torch.randn(B, SMALL.num_points, 6, generator=g)
    return idx, points


def test_forward_shapes_and_loss():
    torch.manual_seed(0)
    m = MeshTransformer(SMALL)
    idx, points = _batch()
    logits, loss = m(idx, points, targets=idx)
    assert logits.shape == (2, 20, SMALL.vocab_out)
    assert SMALL.vocab_out >= PAD + 1 and SMALL.vocab_out % 64 == 0
    assert torch.isfinite(loss) and loss.item() > 0
    loss.backward()
    assert all(p.grad is not None for p in m.parameters())  # every part gets a gradient


def test_kv_cache_matches_full_forward():
    torch.manual_seed(0)
    m = MeshTransformer(SMALL).eval()
    idx, points = _batch()
    with torch.no_grad():
        full, _ = m(idx, points, targets=idx)  # (B, T, V)
        cond = m.encode_points(points)
        cache = m.new_cache(2)
        # an empty cache takes the tokens after BOS (none at first): the model puts BOS first
        steps = [m.step(idx[:, 1:1], cond, cache)]
        steps += [m.step(idx[:, t : t + 1], cond, cache) for t in range(1, 20)]
        assert torch.allclose(torch.stack(steps, 1), full, atol=1e-5)
        cache = m.new_cache(2)  # prefill several tokens, then one at a time
        m.step(idx[:, 1:7], cond, cache)
        assert torch.allclose(m.step(idx[:, 7:8], cond, cache), full[:, 7], atol=1e-5)


def test_right_padding_does_not_change_the_loss():
    torch.manual_seed(0)
    m = MeshTransformer(SMALL).eval()
    idx, points = _batch(B=1, T=12)
    targets = torch.cat([idx[:, 1:], torch.tensor([[EOS]])], 1)
    _, alone = m(idx, points, targets)
    padded = torch.cat([idx, torch.full((1, 5), PAD)], 1)
    padded_t = torch.cat([targets, torch.full((1, 5), IGNORE)], 1)
    _, with_pad = m(padded, points, padded_t)
    assert torch.allclose(alone, with_pad, atol=1e-6)


def test_cross_attention_conditions_the_output():
    torch.manual_seed(0)
    m = MeshTransformer(SMALL).eval()
    idx, points = _batch()
    a, _ = m(idx, points)
    b, _ = m(idx, points.flip(0))
    assert not torch.allclose(a[0], b[0])  # other points, other logits


def test_too_long_raises():
    m = MeshTransformer(SMALL)
    idx = torch.full((1, SMALL.block_size + 1), BOS)
    with pytest.raises(ValueError, match="block_size"):
        m(idx, torch.zeros(1, SMALL.num_points, 6))


def test_bundled_configs():
    tiny, tiny_train = load_config("tiny")
    paper, paper_train = load_config("paper")
    assert (paper.n_layer, paper.n_embd, paper.block_size, paper.num_points) == (
        24,
        1024,
        10000,
        4096,
    )
    assert (paper_train.lr, paper_train.beta1, paper_train.beta2) == (1e-4, 0.9, 0.99)
    assert paper_train.augment and (paper_train.scale_low, paper_train.scale_high) == (0.95, 1.05)
    assert tiny.n_layer <= 4 and tiny.block_size >= 512
    assert MeshTransformer(tiny).num_params() < 5_000_000
    with pytest.raises(ValueError, match="unknown key \\[model\\] n_layers"):
        load_config({"model": {"n_layers": 3}})
    with pytest.raises(FileNotFoundError, match="no such config"):
        load_config("no-such-config")
