"""GAT encoder against a naive per-node loop; masked rows; neighbour-order invariance."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from resform.learning.encoders import (
    EntityAttentionEncoder,
    FlattenEncoder,
    GATEncoder,
    masked_softmax,
)


def naive_gat(enc: GATEncoder, s_self, s_nbr, mask):
    """Per node, per head, per neighbour loop straight from the paper's equations."""
    B, M = s_nbr.shape[0], s_nbr.shape[1]
    H, d = enc.heads, enc.dim
    Wq = enc.w_q.weight.reshape(H, d, -1)
    Wk = enc.w_k.weight.reshape(H, d, -1)
    Wv = enc.w_v.weight.reshape(H, d, -1)
    out = torch.zeros(B, H * d, dtype=s_self.dtype)
    for b in range(B):
        nbrs = [j for j in range(M) if mask[b, j]]
        if not nbrs:
            continue  # empty neighbourhood -> zeros (documented choice)
        for h in range(H):
            a = torch.cat([enc.a_q[h], enc.a_k[h]])
            scores = []
            for j in nbrs:
                z = torch.cat([Wq[h] @ s_self[b], Wk[h] @ s_nbr[b, j]])
                scores.append(F.leaky_relu(a @ z, 0.01))
            alpha = torch.softmax(torch.stack(scores), 0)
            agg = sum(alpha[k] * (Wv[h] @ s_nbr[b, j]) for k, j in enumerate(nbrs))
            out[b, h * d:(h + 1) * d] = torch.sigmoid(agg) - (0.5 if enc.centered else 0.0)
    return out


def _random_graph(B=9, M=5, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    s_self = torch.randn(B, 10, generator=g, dtype=dtype)
    s_nbr = torch.randn(B, M, 6, generator=g, dtype=dtype)
    mask = torch.rand(B, M, generator=g) > 0.4
    mask[0] = False  # a fully masked row
    mask[1] = True  # a full row
    mask[2] = False
    mask[2, 3] = True  # a single neighbour
    return s_self, s_nbr, mask


def test_gat_matches_naive_loop_values_and_gradients():
    for heads, centered in ((1, True), (3, True), (2, False)):
        torch.manual_seed(heads)
        enc = GATEncoder(10, 6, dim=8, heads=heads, centered=centered).double()
        s_self, s_nbr, mask = _random_graph()
        s_self.requires_grad_(True)
        s_nbr.requires_grad_(True)
        fast = enc(s_self, s_nbr, mask)
        ref = naive_gat(enc, s_self, s_nbr, mask)
        assert torch.allclose(fast, ref, atol=1e-10)
        w = torch.randn_like(fast)
        g_fast = torch.autograd.grad((fast * w).sum(), [s_self, s_nbr, enc.a_q, enc.w_k.weight])
        g_ref = torch.autograd.grad((ref * w).sum(), [s_self, s_nbr, enc.a_q, enc.w_k.weight])
        for a, b in zip(g_fast, g_ref, strict=True):
            assert torch.allclose(a, b, atol=1e-10)


def test_fully_masked_rows_are_zero_with_finite_gradients():
    enc = GATEncoder(10, 6, dim=8, heads=2)
    s_self = torch.randn(4, 10, requires_grad=True)
    s_nbr = (torch.randn(4, 6, 6) * 1e4).requires_grad_(True)  # huge padding values too
    mask = torch.zeros(4, 6, dtype=torch.bool)
    out = enc(s_self, s_nbr, mask)
    assert torch.equal(out, torch.zeros_like(out))
    out.sum().backward()
    for p in [s_self, s_nbr, *enc.parameters()]:
        assert p.grad is None or torch.isfinite(p.grad).all()
    alpha = enc.attention(s_self, s_nbr, mask)
    assert torch.equal(alpha, torch.zeros_like(alpha))


def test_attention_on_hand_checked_graph():
    # With a = 0 every logit is 0: attention is uniform over the valid neighbours.
    enc = GATEncoder(10, 6, dim=4, heads=1)
    with torch.no_grad():
        enc.a_q.zero_()
        enc.a_k.zero_()
    mask = torch.tensor([[True, False, True, True]])
    alpha = enc.attention(torch.randn(1, 10), torch.randn(1, 4, 6), mask)
    assert torch.allclose(alpha, torch.tensor([[[1 / 3, 0.0, 1 / 3, 1 / 3]]]))
    # a_k picking the first feature of W_k s_j: the neighbour with the largest score wins.
    with torch.no_grad():
        enc.w_k.weight.zero_()
        enc.w_k.weight[0, 0] = 1.0
        enc.a_k[0, 0] = 1.0
    nbr = torch.zeros(1, 4, 6)
    nbr[0, :, 0] = torch.tensor([0.0, 5.0, 1.0, 2.0])
    alpha = enc.attention(torch.randn(1, 10), nbr, mask)[0, 0]
    expected = torch.softmax(torch.tensor([0.0, 1.0, 2.0]), 0)
    assert torch.allclose(alpha[[0, 2, 3]], expected) and alpha[1] == 0


def test_gat_invariant_to_neighbour_order():
    enc = GATEncoder(10, 6, dim=8, heads=2).double()
    s_self, s_nbr, mask = _random_graph(seed=3)
    perm = torch.tensor([3, 0, 4, 1, 2])
    a = enc(s_self, s_nbr, mask)
    b = enc(s_self, s_nbr[:, perm], mask[:, perm])
    assert torch.allclose(a, b, atol=1e-12)


def test_entity_encoder_masking_and_order():
    enc = EntityAttentionEncoder(10, 6, dim=16, heads=4).double()
    s_self, s_nbr, mask = _random_graph(seed=5)
    out = enc(s_self, s_nbr, mask)
    assert torch.equal(out[0], torch.zeros_like(out[0]))
    perm = torch.tensor([2, 4, 0, 3, 1])
    assert torch.allclose(out, enc(s_self, s_nbr[:, perm], mask[:, perm]), atol=1e-12)
    # padding content does not leak into the output
    junk = s_nbr.clone()
    junk[~mask] = 1e3
    assert torch.allclose(out, enc(s_self, junk, mask), atol=1e-12)
    (out.sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)


def test_flatten_encoder_zeroes_padding():
    enc = FlattenEncoder(6, 5)
    s_self, s_nbr, mask = _random_graph(seed=1, dtype=torch.float32)
    out = enc(s_self, s_nbr, mask)
    assert out.shape == (9, 35) and torch.equal(out[0], torch.zeros(35))


def test_masked_softmax_never_nan():
    logits = torch.tensor([[1e30, -1e30, 0.0], [float("inf"), 0.0, 0.0]])
    mask = torch.tensor([[False, False, False], [False, True, True]])
    w = masked_softmax(logits, mask)
    assert torch.isfinite(w).all()
    assert torch.equal(w[0], torch.zeros(3)) and torch.allclose(w[1], torch.tensor([0, .5, .5]))


def test_running_norm_matches_batch_statistics():
    from resform.learning.networks import RunningNorm

    norm = RunningNorm(3)
    g = torch.Generator().manual_seed(0)
    chunks = [torch.randn(50, 3, generator=g) * 3 + 1 for _ in range(4)]
    mask = torch.rand(200, generator=g) > 0.3
    for k, c in enumerate(chunks):
        norm.update(c, mask[50 * k:50 * (k + 1)])
    allx = torch.cat(chunks)[mask]
    assert torch.allclose(norm.mean, allx.mean(0), atol=1e-5)
    assert torch.allclose(norm.var, allx.var(0, unbiased=False), atol=1e-4)
    assert norm.count.item() == mask.sum().item()


def test_link_estimate_loss_by_hand():
    """The auxiliary loss: the readout's squared error on the 6 link fields against the
    true ones, averaged over the samples that have a neighbour; the encoder sees o1 blanked
    as the attack blanks it."""
    from resform.learning.networks import EncodedMLP

    torch.manual_seed(0)
    net = EncodedMLP("gat", 3, 4, normalize=False, fuse="estimate")
    with torch.no_grad():
        net.link_readout.weight.zero_()
        net.link_readout.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, 2.0]))
    true_self = torch.zeros(3, 10)
    true_self[:, 3:9] = torch.tensor([[1.0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0],
                                      [5.0, 5, 5, 5, 5, 5]])
    true_self[:, 9] = 1.0
    nbr = torch.randn(3, 3, 6)
    mask = torch.tensor([[True, False, False], [True, True, False], [False, False, False]])
    loss = net.link_estimate_loss(true_self, nbr, mask).detach()
    # sample 0: error only in the last field (2)^2 = 4; sample 1: 1 + 4 = 5; sample 2: no
    # neighbour, not counted
    assert float(loss) == pytest.approx((4.0 + 5.0) / 2)
    # the encoder's query is o1 blanked: the link fields and the flag do not matter
    with torch.no_grad():
        torch.nn.init.normal_(net.link_readout.weight)
    seen = []
    hook = net.encoder.w_q.register_forward_hook(lambda m, args, out: seen.append(args[0]))
    net.link_estimate_loss(true_self, nbr, mask)
    hook.remove()
    assert seen[0].shape[0] == 2  # training mode: only the rows with a neighbour
    assert torch.equal(seen[0][:, 3:], torch.zeros(2, 7))
    # the concat actor has no readout to train
    with pytest.raises(ValueError, match="estimate"):
        EncodedMLP("gat", 3, 4, normalize=False).link_estimate_loss(true_self, nbr, mask)


@pytest.mark.parametrize("encoder", ["gat", "entity"])
def test_link_estimator_learns_the_slot_error_from_neighbours(encoder):
    """Trained on the auxiliary loss alone, the GAT's readout recovers a follower's slot
    error and the leader's velocity from neighbours that hold their slots (then each
    neighbour row is exactly the slot error, docs/observation.md) far better than the best
    constant readout."""
    from resform.learning.networks import EncodedMLP
    from resform.simulation.core import SimParams, link_truth, reset
    from resform.simulation.scenario import load_scenario

    torch.manual_seed(0)
    params = SimParams.from_scenario(load_scenario("circle"))
    B = 256
    st = reset(params, B, torch.Generator().manual_seed(0)).state
    slots = st.pos[:, :1] + params.offsets_all
    slots[:, 1] += 0.25 * (2 * torch.rand(B, 3) - 1)  # F2 off its slot, the others on theirs
    vel = (2 * torch.rand(B, 1, 3) - 1).expand_as(st.vel).clone()  # the formation's velocity
    truth = link_truth(params, st._replace(pos=slots, vel=vel))
    so, nb, mk = truth.self_obs[:, 0], truth.nbr_obs[:, 0], truth.nbr_mask[:, 0]
    assert bool(mk.any(-1).all())
    net = EncodedMLP(encoder, mk.shape[-1], 4, normalize=False, fuse="estimate")
    with torch.no_grad():
        net.link_readout.weight.zero_()
        net.link_readout.bias.copy_(so[:, 3:9].mean(0))  # the best constant readout
    before = float(net.link_estimate_loss(so, nb, mk).detach())
    opt = torch.optim.Adam([*net.encoder.parameters(), *net.link_readout.parameters()], 1e-2)
    for _ in range(300):
        opt.zero_grad()
        net.link_estimate_loss(so, nb, mk).backward()
        opt.step()
    after = float(net.link_estimate_loss(so, nb, mk).detach())
    assert after < 0.1 * before, (before, after)


def test_link_readout_reads_the_aggregate_before_the_sigmoid():
    """``estimate``: the GAT's link readout takes ``sum_j alpha_ji W_v s_j`` (linear in the
    rows: one neighbour gives ``W_v s_j`` exactly); the encoder's output is still
    ``sigmoid - 1/2``."""
    from resform.learning.networks import EncodedMLP

    torch.manual_seed(0)
    net = EncodedMLP("gat", 3, 4, normalize=False, fuse="estimate")
    so, nb = torch.randn(2, 10), torch.randn(2, 3, 6)
    mask = torch.tensor([[True, False, False], [False, False, False]])
    out, agg = net._encode(so, nb, mask)
    torch.testing.assert_close(agg[0], net.encoder.w_v(nb[0, 0]))
    torch.testing.assert_close(out[0], torch.sigmoid(agg[0]) - 0.5)
    assert torch.equal(agg[1], torch.zeros_like(agg[1]))
    # The row subset changes the matmul's batch shape, so equal up to rounding only.
    torch.testing.assert_close(out, net.encoder(so, nb, mask))


def test_estimate_fusion_acts_on_the_estimate_as_if_linked():
    """``fuse = "estimate"``: a jammed follower with a neighbour gets exactly the action a
    linked follower would get whose link fields were the estimate; linked rows and jammed
    rows without a neighbour go through the trunk on their own o1."""
    from resform.learning.networks import Actor

    torch.manual_seed(0)
    act = Actor("gat", 3, normalize=False, fuse="estimate")
    assert act.net.trunk[0].in_features == 10
    so = torch.randn(3, 10)
    so[:, 9] = torch.tensor([1.0, 0.0, 0.0])
    so[1:, 3:9] = 0.0
    nb = torch.randn(3, 3, 6)
    mask = torch.tensor([[False] * 3, [True, True, False], [False] * 3])
    with torch.no_grad():
        out = act(so, nb, mask)
        est = act.net.link_readout(act.net.encoder.forward_with_aggregate(so, nb, mask)[1])
        as_linked = so.clone()
        as_linked[1, 3:9] = est[1]
        as_linked[1, 9] = 1.0
        want = torch.tanh(act.net.trunk(as_linked))
    torch.testing.assert_close(out, want)


def test_weights_saved_with_the_old_readout_name_load():
    """The shipped GAT's weights name the link readout ``fill``: they load into
    ``link_readout`` unchanged."""
    from resform.learning.networks import Actor

    torch.manual_seed(0)
    act = Actor("gat", 3, normalize=False, fuse="estimate")
    old = {k.replace("link_readout.", "fill."): v.clone() for k, v in act.state_dict().items()}
    assert any(k.startswith("net.fill.") for k in old)
    other = Actor("gat", 3, normalize=False, fuse="estimate")
    other.load_state_dict(old)
    assert all(torch.equal(v, act.state_dict()[k]) for k, v in other.state_dict().items())


@pytest.mark.parametrize("encoder, fuse", [("gat", "estimate"), ("gat", "concat"),
                                           ("entity", "estimate"), ("flatten", "concat")])
def test_training_mode_skips_rows_without_neighbours_exactly(encoder, fuse):
    """In training mode the encoder runs only on rows with a neighbour; the outputs and
    the gradients equal the evaluation mode's dense pass. A batch with no neighbour at all
    still gives every encoder parameter a (zero) gradient, as the dense pass does."""
    from resform.learning.networks import Actor

    torch.manual_seed(0)
    act = Actor(encoder, 4, hidden=32, normalize=False, fuse=fuse)
    so = torch.randn(2, 5, 10)
    so[..., 9] = (torch.rand(2, 5) < 0.5).float()
    nb = torch.randn(2, 5, 4, 6)
    mask = torch.rand(2, 5, 4) < 0.5
    mask[so[..., 9] == 1] = False  # the dual mode: no neighbour rows with the link up
    grads = {}
    for mode in ("eval", "train"):
        getattr(act, mode)()
        act.zero_grad()
        out = act(so, nb, mask)
        (out * torch.arange(4.0)).sum().backward()
        grads[mode] = (out.detach(), {k: p.grad.clone() for k, p in act.named_parameters()
                                      if p.grad is not None})
    torch.testing.assert_close(grads["train"][0], grads["eval"][0])
    assert grads["train"][1].keys() == grads["eval"][1].keys()
    for k, g in grads["eval"][1].items():
        torch.testing.assert_close(grads["train"][1][k], g, msg=k)
    act.train()
    act.zero_grad()
    act(so, nb, torch.zeros_like(mask)).sum().backward()
    for k, p in act.net.encoder.named_parameters():
        assert p.grad is not None and not p.grad.any(), k
