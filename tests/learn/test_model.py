import pytest
import torch

from twin.learn.model import MODEL_KINDS, ModelConfig, TactileModel, build_model, parameter_counts

EXPECTED = {"vit_lstm": 1_580_836, "lstm_only": 1_567_204, "vit_only": 523_336}


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_parameter_counts(kind):
    c = parameter_counts(build_model(kind))
    print(kind, c)
    assert c["total"] == EXPECTED[kind]
    assert c["head_tactile"] == 500 * 912 + 912 and c["head_joint"] == c["head_leader"] == 500 * 16 + 16
    if kind == "vit_lstm":
        assert abs(c["total"] - 1.58e6) < 0.01e6
        assert c["cell"] == 4 * 500 * (36 + 500) + 2 * 4 * 500  # LSTMCell(36, 500)
        assert c["encoder"] == 19 * 48 * 20 + 19 * 20 + 20 + 3 * 4404 + 40  # unshared embed, CLS, 3 layers, LN
    if kind == "lstm_only":
        assert c["encoder"] == 912 * 20 + 20
    if kind == "vit_only":
        assert c["cell"] == 36 * 500 + 500


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_shapes_and_batched_equals_stepwise(kind):
    torch.manual_seed(0)
    m = build_model(kind)
    B, T = 3, 12
    tac, jnt = torch.rand(B, T, 19, 48), torch.rand(B, T, 16)
    with torch.no_grad():
        out, state = m(tac[:, 0], jnt[:, 0])
        assert out.joint.shape == (B, 16) and out.leader.shape == (B, 16) and out.tactile.shape == (B, 912)
        assert state[0].shape == (B, 500) and state[1].shape == (B, 500)
        feat, att = m.encode(tac, return_attention=True)
        assert feat.shape == (B, T, 20)
        assert (att is None) == (kind == "lstm_only")
        a = m.forward_sequence(tac, jnt, return_hidden=True, return_attention=True)
        b = m.forward_sequence_stepwise(tac, jnt, return_hidden=True, return_attention=True)
    assert a.joint.shape == (B, T, 16) and a.leader.shape == (B, T, 16) and a.tactile.shape == (B, T, 912)
    assert a.hidden.shape == (B, T, 500)
    for x, y in zip(a, b):
        if isinstance(x, torch.Tensor):
            assert torch.allclose(x, y, atol=1e-5, rtol=0), (x - y).abs().max()
    for x, y in zip(a.state, b.state):
        assert torch.allclose(x, y, atol=1e-5, rtol=0)
    if kind != "lstm_only":
        assert a.attention.shape == (B, T, 3, 19)
        assert torch.all(a.attention.sum(-1) <= 1 + 1e-6)  # the rest is CLS -> CLS


def test_state_carries_over():
    torch.manual_seed(0)
    m = build_model("vit_lstm")
    tac, jnt = torch.rand(2, 10, 19, 48), torch.rand(2, 10, 16)
    with torch.no_grad():
        full = m.forward_sequence(tac, jnt)
        first = m.forward_sequence(tac[:, :4], jnt[:, :4])
        rest = m.forward_sequence(tac[:, 4:], jnt[:, 4:], state=first.state)
    assert torch.allclose(full.tactile[:, 4:], rest.tactile, atol=1e-5)


def test_dead_tokens_masked_from_attention():
    torch.manual_seed(0)
    alive = [True] * 19
    alive[5] = False
    m = build_model("vit_lstm", alive=alive)
    tac = torch.rand(2, 19, 48)
    with torch.no_grad():
        f1, att = m.encode(tac, return_attention=True)
        tac2 = tac.clone()
        tac2[:, 5] = 123.0
        f2, _ = m.encode(tac2)
    assert torch.all(att[:, :, 5] == 0)
    assert torch.allclose(f1, f2, atol=1e-6)  # a dead token cannot change the CLS feature
    with pytest.raises(ValueError, match="alive"):
        TactileModel(ModelConfig(alive=[False] * 19))
    with pytest.raises(ValueError, match="kind"):
        TactileModel(ModelConfig(kind="transformer"))


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_residual_outputs_predict_the_change_from_the_input(kind):
    """Same parameters as Table I; zero heads predict "nothing changes"; every unroll path agrees."""
    torch.manual_seed(0)
    m = build_model(kind, residual_outputs=True)
    assert parameter_counts(m)["total"] == EXPECTED[kind]
    B, T = 2, 9
    tac, jnt = torch.rand(B, T, 19, 48), torch.rand(B, T, 16)
    with torch.no_grad():
        a = m.forward_sequence(tac, jnt)
        b = m.forward_sequence_stepwise(tac, jnt)
        c = m.forward_sequence_closed_loop(tac, jnt, 0.0)
        for x, y, z in zip(a[:3], b[:3], c[:3]):
            assert torch.allclose(x, y, atol=1e-5) and torch.allclose(x, z, atol=1e-5)
        assert (a.joint < 0).any() or (a.joint - jnt).abs().max() > 0  # a plain linear change, no LeakyReLU
        for head in (m.head_joint, m.head_leader, m.head_tactile):
            head.weight.zero_()
            head.bias.zero_()
        z = m.forward_sequence(tac, jnt)
    assert torch.equal(z.joint, jnt) and torch.equal(z.leader, jnt)
    assert torch.equal(z.tactile, tac.reshape(B, T, 912))
    with pytest.raises(ValueError, match="residual_outputs"):
        m.heads(torch.zeros(1, 500))
