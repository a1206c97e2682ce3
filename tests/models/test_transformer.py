"""The causal-transformer policy (gate / corrector): shapes, pad token, causal mask, T = 1,
the cached-feature path, and that it can learn."""
import pytest
import torch

from ultrahit.models import CausalTransformerPolicy, EncoderConfig, PolicyConfig

torch.set_num_threads(1)  # 1 thread: far faster on the shared, oversubscribed cores


def small(task="gate", T=5, **kw):
    return PolicyConfig(task=task, seq_len=T, encoder=EncoderConfig("resnet_small", 32), d_image=32,
                        d_action_embed=16, d_action=32, n_layers=2, n_heads=4, mlp_ratio=2, dropout=0.0, **kw)


def test_paper_configuration_matches_the_paper():
    c = PolicyConfig()
    assert ((c.encoder.kind, c.encoder.out_dim, c.d_image, c.d_action_embed, c.d_action)
            == ("deit_tiny", 192, 256, 128, 256))
    assert (c.d_token, c.n_layers, c.n_heads, c.mlp_ratio, c.seq_len) == (512, 4, 8, 4, 5)
    assert c.pad_action == 12 and PolicyConfig(task="corrector").num_classes == 12 and c.num_classes == 2


def test_shapes_pad_token_and_single_frame_variant():
    torch.manual_seed(0)
    m = CausalTransformerPolicy(small()).eval()
    x = torch.rand(3, 5, 1, 32, 32)
    hist = torch.tensor([[12, 12, 12, 0], [0, 0, 3, 3], [12, 2, 2, 10]])
    assert m(x, hist).shape == (3, 2)
    assert m.action_embed.num_embeddings == 13  # 12 actions + the learned pad token
    tokens = m.tokens(m.encode(x.reshape(15, 1, 32, 32)).reshape(3, 5, -1), hist)
    pad_part = m.action_mlp(m.action_embed(torch.tensor([12])))[0]
    # the last token carries the pad action in every window
    assert torch.allclose(tokens[:, -1, 32:] - m.pos_embed[0, -1, 32:], pad_part.expand(3, -1), atol=1e-6)
    with pytest.raises(ValueError, match="action ids"):
        m(x, torch.full((3, 4), 13))
    with pytest.raises(ValueError, match="features must be"):
        m.forward_features(torch.rand(3, 4, 128), hist[:, :3])
    one = CausalTransformerPolicy(small("corrector", T=1)).eval()
    assert one(torch.rand(2, 1, 1, 32, 32), torch.zeros(2, 0, dtype=torch.long)).shape == (2, 12)


def test_causal_mask_later_tokens_never_change_earlier_outputs():
    torch.manual_seed(0)
    m = CausalTransformerPolicy(small()).eval()
    f = torch.rand(2, 5, m.config.encoder.out_dim)
    hist = torch.tensor([[1, 2, 3, 4], [5, 6, 7, 8]])
    ref = m.hidden_states(f, hist)
    for k in range(4):
        f2, h2 = f.clone(), hist.clone()
        f2[:, k + 1:] = torch.rand_like(f2[:, k + 1:])
        h2[:, k + 1:] = 11  # actions at positions after k
        out = m.hidden_states(f2, h2)
        assert torch.allclose(out[:, :k + 1], ref[:, :k + 1], atol=1e-5), k
        assert not torch.allclose(out[:, k + 1:], ref[:, k + 1:], atol=1e-3)


def test_cached_features_and_batch_once_encoding_give_the_same_logits():
    torch.manual_seed(0)
    m = CausalTransformerPolicy(small()).eval()
    frames = torch.rand(6, 1, 32, 32)
    inverse = torch.tensor([[0, 0, 1, 2, 3], [1, 2, 3, 4, 5]])  # windows share frames
    hist = torch.tensor([[12, 12, 0, 0], [0, 0, 0, 1]])
    a = m(frames, hist, inverse=inverse)
    b = m(frames[inverse], hist)  # naive: every window frame encoded
    c = m.forward_features(m.encode(frames)[inverse], hist)
    assert torch.allclose(a, b, atol=1e-5) and torch.allclose(a, c, atol=1e-5)


def test_a_tiny_policy_overfits_a_small_batch():
    torch.manual_seed(0)
    m = CausalTransformerPolicy(small("corrector", T=3))
    f = torch.randn(16, 3, m.config.encoder.out_dim)  # cached-feature path: the heads learn alone
    hist = torch.randint(0, 13, (16, 2))
    y = torch.randint(0, 12, (16,))
    opt = torch.optim.Adam([p for n, p in m.named_parameters() if not n.startswith("encoder.")], lr=3e-3)
    for _ in range(80):
        loss = torch.nn.functional.cross_entropy(m(f, hist), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.eval()
    assert (m(f, hist).argmax(-1) == y).float().mean() == 1.0
