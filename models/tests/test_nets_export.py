import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from exogate_train import nets
from exogate_train.export import export_onnx


def _warm_bn(m, x):
    """A few training-mode forwards so BatchNorm running stats differ from their init."""
    m.train()
    with torch.no_grad():
        for _ in range(3):
            m(x)
    return m.eval()


def _ort(path, x):
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return s, s.run(None, {"window": x})


CASES = {
    "ensemble-gait-phase": lambda c, w: nets.EnsembleExport(
        nets.Ensemble(c, w, heads=2, tanh=True, n_branches=3, filters=5, kernel=nets.tcn_kernel_for(w, 6, [1, 2, 4]))),
    "ensemble-synthetic": lambda c, w: nets.EnsembleExport(
        nets.Ensemble(c, w, heads=1, tanh=False, n_branches=7, filters=4, kernel=nets.tcn_kernel_for(w, 20, [1, 2, 4]))),
    "ae-lof": lambda c, w: nets.AEExport(nets.ConvAE(c, w)),
    "gan": lambda c, w: nets.DOutput(_warm_bn(nets.Discriminator(c, w), torch.randn(8, c, w))),
}
OUTPUTS = {"ensemble-gait-phase": ["branches"], "ensemble-synthetic": ["branches"], "ae-lof": ["latent", "reconstruction"],
           "gan": ["d"]}


@pytest.mark.parametrize("arch", list(CASES))
@pytest.mark.parametrize("shape", [(6, 100), (16, 175)])
def test_onnx_export_matches_pytorch(arch, shape, tmp_path):
    torch.manual_seed(0)
    c, w = shape
    m = CASES[arch](c, w)
    _warm_bn(m, torch.randn(32, c, w) * 1.5 + 0.3)
    path = tmp_path / "model.onnx"
    export_onnx(m, torch.randn(2, c, w), path, OUTPUTS[arch])
    model = onnx.load(str(path))
    assert [i.name for i in model.graph.input] == ["window"]
    assert [o.name for o in model.graph.output] == OUTPUTS[arch]
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    for batch in (1, 5):  # dynamic batch axis
        x = torch.randn(batch, c, w)
        with torch.no_grad():
            ref = m(x)
        ref = ref if isinstance(ref, tuple) else (ref,)
        _, got = _ort(path, x.numpy())
        for r, g in zip(ref, got):
            assert g.shape == tuple(r.shape)
            np.testing.assert_allclose(g, r.numpy(), atol=1e-5, rtol=1e-5)
    shapes = {"ensemble-gait-phase": (7 if arch == "ensemble-synthetic" else 3, 2)}
    if arch.startswith("ensemble"):
        assert got[0].shape[1:] == ((3, 2) if arch == "ensemble-gait-phase" else (7, 1))
    if arch == "ae-lof":
        assert got[0].shape[1] == 28 and got[1].shape[1:] == (c, w)
    if arch == "gan":
        assert ((got[0] > 0) & (got[0] < 1)).all()
    del shapes


def test_tcn_crop_equals_full_causal_padding():
    torch.manual_seed(1)
    for w in (175, 100, 40):  # receptive field 134: inside, beyond and far beyond the window
        m = _warm_bn(nets.Ensemble(4, w, heads=2, tanh=True, n_branches=2, filters=5, kernel=20), torch.randn(16, 4, w))
        x = torch.randn(3, 4, w)
        with torch.no_grad():
            np.testing.assert_allclose(m(x).numpy(), m(x, full=True).numpy(), atol=1e-6)


def test_tcn_is_causal_with_receptive_field():
    torch.manual_seed(2)
    m = _warm_bn(nets.Ensemble(3, 175, heads=1, tanh=False, n_branches=2, filters=4, kernel=20), torch.randn(8, 3, 175))
    rf = m.branches[0].receptive_field
    assert rf == 1 + 19 * 7 == 134
    x = torch.randn(1, 3, 175)
    y = x.clone()
    y[..., : 175 - rf] += 10.0  # outside the receptive field: no effect
    z = x.clone()
    z[..., 175 - rf] += 10.0  # the oldest sample inside it: an effect
    with torch.no_grad():
        assert torch.equal(m(x), m(y))
        assert not torch.equal(m(x), m(z))


def test_shape_adaptation():
    assert nets.tcn_kernel_for(175, 20, [1, 2, 4]) == 20
    k = nets.tcn_kernel_for(100, 20, [1, 2, 4])
    assert 1 + (k - 1) * 7 <= 100 and 1 + k * 7 > 100
    ae = nets.ConvAE(16, 175)
    assert ae.strides == [5, 5, 1] and ae.lengths == [175, 35, 7, 7] and ae.latent_dim == 28
    ae6 = nets.ConvAE(6, 100)
    assert ae6.latent_dim == 28 and ae6.lengths[0] == 100
    z, rec = ae6(torch.randn(2, 6, 100))
    assert z.shape == (2, 28) and rec.shape == (2, 6, 100)
    g = nets.Generator(6, 100, latent_steps=20)
    assert g(torch.randn(3, 10, 20)).shape == (3, 6, 100)
    assert nets.Discriminator(6, 100)(torch.randn(3, 6, 100)).shape == (3, 1)
    e = nets.Ensemble(6, 100, heads=2, tanh=True, kernel=k)
    assert e(torch.randn(2, 6, 100)).shape == (2, 7, 2)


def test_ae_latent_is_channel_major():
    torch.manual_seed(3)
    ae = nets.ConvAE(16, 175).eval()
    x = torch.randn(2, 16, 175)
    with torch.no_grad():
        z, _ = ae(x)
        enc = ae.encode(x)
    assert enc.shape == (2, 4, 7)
    np.testing.assert_array_equal(z.numpy()[:, :7], enc.numpy()[:, 0, :])
