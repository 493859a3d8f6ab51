"""The oneDNN route of the float32 CPU linear layers (`cpu_float32_linear=onednn`) against torch's own products:
forward, both gradients, second derivatives, the compiled op; where it steps aside; how the models use it."""

import pytest
import torch
import torch.nn.functional as F

from lerobot_sd2ail.compilation import compiler_works
from lerobot_sd2ail.cpu_linear import MIN_MACS, ensemble_linear, linear, onednn_available, set_backend

needs_onednn = pytest.mark.skipif(not onednn_available(), reason="this torch build has no oneDNN linear")


@pytest.fixture
def onednn_calls(monkeypatch) -> list:
    """Every oneDNN product taken from here on (a test of the route fails if it never ran)."""
    from lerobot_sd2ail import internals

    calls: list = []
    onednn_linear = internals.onednn_linear
    monkeypatch.setattr(internals, "onednn_linear", lambda *args: calls.append(args) or onednn_linear(*args))
    return calls


def _inputs(rows: int, n_in: int, n_out: int, weight_view: str, bias: bool, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(rows, n_in, generator=g, dtype=torch.float64)
    if weight_view == "transposed":  # (out, in) with strides (1, out), as `W_x^T` stacked on the time table
        w = torch.randn(n_in, n_out, generator=g, dtype=torch.float64).t()
    elif weight_view == "column slice":  # the first layer's state-action half of a wider weight
        w = torch.randn(n_out, n_in + 10, generator=g, dtype=torch.float64)[:, :n_in]
    else:
        w = torch.randn(n_out, n_in, generator=g, dtype=torch.float64)
    b = torch.randn(n_out, generator=g, dtype=torch.float64) if bias else None
    return x, w, b


def _float32_leaves(*tensors):
    return [None if t is None else t.float().detach().requires_grad_() for t in tensors]


@needs_onednn
@pytest.mark.parametrize("weight_view", ["contiguous", "transposed", "column slice"])
@pytest.mark.parametrize("bias", [True, False])
def test_onednn_linear_and_its_gradients_match_float64(weight_view, bias, onednn_calls):
    """y = x W^T + b and dL/dx, dL/dW, dL/db of L = sum(y * c), against the same products in float64."""
    x64, w64, b64 = _inputs(300, 24, 256, weight_view, bias)
    c = torch.randn(300, 256, generator=torch.Generator().manual_seed(1))
    x, w, b = _float32_leaves(x64, w64, b64)
    y = linear(x, w, b, "onednn")
    grads = torch.autograd.grad((y * c).sum(), [t for t in (x, w, b) if t is not None])
    x64, w64, b64 = (None if t is None else t.requires_grad_() for t in (x64, w64, b64))
    y64 = F.linear(x64, w64, b64)
    grads64 = torch.autograd.grad((y64 * c.double()).sum(), [t for t in (x64, w64, b64) if t is not None])
    assert y.dtype == torch.float32 and torch.allclose(y.double(), y64, rtol=1e-5, atol=1e-4)
    for got, want in zip(grads, grads64, strict=True):
        assert torch.allclose(got.double(), want, rtol=1e-5, atol=1e-3), (got - want).abs().max()
    assert len(onednn_calls) == 3  # y, dL/dx, dL/dW


@needs_onednn
def test_a_strided_bias_is_read_as_its_values(onednn_calls):
    x, w, _ = _float32_leaves(*_inputs(256, 32, 64, "contiguous", False))
    bias = torch.randn(64, 2)[:, 0]  # every other float of a wider tensor
    assert torch.allclose(linear(x, w, bias, "onednn"), F.linear(x, w, bias), rtol=1e-5, atol=1e-5)
    assert len(onednn_calls) == 1


@needs_onednn
def test_second_derivatives_go_through_the_onednn_route_as_through_torch(onednn_calls):
    """A gradient-penalty-like loss, ||dD/dx||^2 with D a two-layer tanh net, differentiated again by the weights."""
    x, w1, b1 = _float32_leaves(*_inputs(256, 32, 64, "contiguous", True))
    w2 = torch.randn(64, 64, generator=torch.Generator().manual_seed(2)).requires_grad_()

    def penalty_grads(backend: str):
        d = linear(torch.tanh(linear(x, w1, b1, backend)), w2, None, backend).sum()
        (dx,) = torch.autograd.grad(d, x, create_graph=True)
        return torch.autograd.grad(dx.pow(2).sum(), [w1, b1, w2])

    onednn = penalty_grads("onednn")
    assert len(onednn_calls) >= 8  # 2 forward products, their 3 backward ones, and those again for the second pass
    for got, want in zip(onednn, penalty_grads("aten"), strict=True):
        assert (got - want).abs().max() <= 1e-5 * want.abs().max()


@needs_onednn
def test_the_route_steps_aside_for_small_products_autocast_and_other_dtypes(onednn_calls):
    """Bitwise torch's own result, and no oneDNN call, wherever the call would not pay or does not apply."""
    calls = onednn_calls
    small = _float32_leaves(*_inputs(1, 11, 256, "contiguous", True))  # one observation: 2816 multiply-adds
    assert small[0].shape[0] * 11 * 256 < MIN_MACS
    assert torch.equal(linear(*small, "onednn"), F.linear(*small))
    x, w, b = _float32_leaves(*_inputs(512, 64, 64, "contiguous", True))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = linear(x, w, b, "onednn")
        assert y.dtype == torch.bfloat16 and torch.equal(y, F.linear(x, w, b))
    x64, w64, b64 = _inputs(512, 64, 64, "contiguous", True)
    assert torch.equal(linear(x64, w64, b64, "onednn"), F.linear(x64, w64, b64))
    assert not calls
    assert torch.allclose(linear(x, w, b, "onednn"), F.linear(x, w, b), rtol=1e-5, atol=1e-5) and len(calls) == 1


@needs_onednn
def test_ensemble_linear_and_its_gradients_match_the_batched_matmul(onednn_calls):
    g = torch.Generator().manual_seed(3)
    rows = torch.randn(256, 14, generator=g).requires_grad_()
    w = torch.randn(2, 14, 256, generator=g).requires_grad_()
    b = torch.randn(2, 1, 256, generator=g).requires_grad_()
    c = torch.randn(2, 256, 256, generator=g)

    def value_and_grads(backend: str):
        y = ensemble_linear(rows.expand(2, -1, -1), w, b, backend)  # the critics' shared (s, a) rows
        return y, *torch.autograd.grad((y * c).sum(), [rows, w, b])

    aten = value_and_grads("aten")
    assert torch.equal(aten[0], torch.baddbmm(b, rows.expand(2, -1, -1), w))
    for got, want in zip(value_and_grads("onednn"), aten, strict=True):
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-4), (got - want).abs().max()
    assert len(onednn_calls) == 6  # per member: y, dx, dW


@needs_onednn
@pytest.mark.skipif(not compiler_works("cpu"), reason="torch.compile does not work here")
def test_the_compiled_op_matches_the_eager_route(onednn_calls):
    """Inside torch.compile the route is a custom op with the same forward and backward."""
    from lerobot_sd2ail.cpu_linear import Linear

    layer = Linear(24, 256)
    set_backend(layer, "onednn")
    x = torch.randn(512, 24, generator=torch.Generator().manual_seed(4)).requires_grad_()

    def loss(v):
        return torch.tanh(layer(v)).pow(2).sum()

    eager = torch.autograd.grad(loss(x), [x, layer.weight, layer.bias])
    onednn_calls.clear()
    compiled_loss = torch.compile(loss, dynamic=False)(x)
    compiled = torch.autograd.grad(compiled_loss, [x, layer.weight, layer.bias])
    assert len(onednn_calls) >= 3  # the compiled forward and backward call the op (tracing may add calls)
    assert torch.allclose(compiled_loss, loss(x), rtol=1e-5)
    for got, want in zip(compiled, eager, strict=True):
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("autocast", [False, True])
def test_the_aten_route_computes_the_noise_predictor_with_torchs_products_bit_for_bit(autocast):
    """eps_phi on the default route is exactly the time-table formula written with addmm / mm / nn.Linear, in
    float32 with its gradients and under bfloat16 autocast (the no-grad passes)."""
    from lerobot_sd2ail.diffusion import NoisePredictor

    torch.manual_seed(0)
    net = NoisePredictor(14, 10, hidden_dim=64)
    x, t = torch.randn(200, 14), torch.randint(0, 10, (200,))
    mid = torch.nn.Sequential(*net.mid[1:])

    def by_formula() -> tuple[torch.Tensor, torch.Tensor]:
        first = net.mid[0]
        table = torch.addmm(first.bias, net.time_mlp(torch.arange(10)), first.weight[:, 14:].t())
        w_x = first.weight[:, :14].t()
        return (mid(torch.cat([x, torch.eye(10)[t]], 1) @ torch.cat([w_x, table], 0)),
                mid(torch.addmm(table[3], x, w_x)))

    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        ours, formula = (net(x, t), net(x, 3)), by_formula()
    for a, b in zip(ours, formula, strict=True):
        assert torch.equal(a, b)
        if not autocast:
            grads = [torch.autograd.grad(v.pow(2).sum(), list(net.parameters()), allow_unused=True, retain_graph=True)
                     for v in (a, b)]
            assert all(g is h or torch.equal(g, h) for g, h in zip(*grads, strict=True))


def _policy(hopper_demos, **overrides):
    """A policy at the paper's network sizes (so its products take the route), small batches otherwise."""
    from test_policy import make

    paper_sizes = {"agent_batch_size": 256, "disc_hidden_dim": 256, "actor_hidden_dims": [256, 256],
                   "critic_hidden_dims": [256, 256], "expert_batch_size": 32, "num_generated_per_update": 64,
                   "pseudo_to_real_ratio": 2}
    return make(hopper_demos, **{**paper_sizes, **overrides})


@needs_onednn
def test_the_policy_routes_every_network_as_configured(hopper_demos):
    def backends(**overrides) -> set[str]:
        policy = _policy(hopper_demos, **overrides)
        return {m.linear_backend for m in policy.modules() if hasattr(m, "linear_backend")}

    assert backends(cpu_float32_linear="onednn") == {"onednn"}
    assert backends() == {"aten"}


@needs_onednn
def test_a_seeded_run_learns_the_same_on_either_route(hopper_demos, onednn_calls):
    """20 updates of the paper's network sizes from one seed: every logged loss and confidence agrees to 1e-5 (the
    routes differ in the last bits of each product, not in what is computed)."""
    from types import SimpleNamespace

    from test_run_options import Trainer

    from lerobot_sd2ail.context import TrainContext

    logs = {}
    for backend in ("aten", "onednn"):
        torch.manual_seed(0)
        policy = _policy(hopper_demos, cpu_float32_linear=backend)
        policy.train_context = TrainContext(40, 0, None, None, None, {}, None, 1, 0, SimpleNamespace())  # seed 0
        trainer = Trainer(policy)
        logs[backend] = [{k: float(v) for k, v in trainer.step().items() if k.startswith(("loss", "d_"))}
                         for _ in range(40)]
    assert onednn_calls  # the onednn run took the route
    updated = [(a, o) for a, o in zip(logs["aten"], logs["onednn"], strict=True) if "loss_critic" in a]
    assert len(updated) >= 20
    for aten, onednn in updated:
        assert aten.keys() == onednn.keys()
        for key, value in aten.items():
            assert onednn[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key


@pytest.mark.slow
@needs_onednn
@pytest.mark.skipif(not compiler_works("cpu"), reason="torch.compile does not work here")
def test_compiled_passes_on_the_onednn_route_compute_what_the_eager_default_passes_do(onednn_calls):
    """All-T confidence, reverse samples, training confidence and its gradients at routed sizes (256 hidden units)."""
    from test_device import passes

    from lerobot_sd2ail.diffusion import GaussianDiffusion

    torch.manual_seed(0)
    diffusion = GaussianDiffusion(14, slice(11, 14), hidden_dim=256)
    x = torch.randn(512, 14) * 3.0
    eager = passes(diffusion, x)
    set_backend(diffusion, "onednn")
    assert diffusion.compile_passes()
    compiled = passes(diffusion, x)
    assert onednn_calls  # the float32 training pass took the route (the bfloat16 ones are aten's where bf16 is native)
    for e, c in zip(eager, compiled, strict=True):
        torch.testing.assert_close(c, e, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
@needs_onednn
def test_lerobot_train_runs_on_the_onednn_route_and_its_checkpoint_keeps_it(hopper_demos, tmp_path):
    from test_train import TINY, data_args, train

    from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy

    routed = ["--policy.agent_batch_size=256", "--policy.disc_hidden_dim=256", "--policy.cpu_float32_linear=onednn"]
    train([*TINY, *data_args(hopper_demos), *routed, "--steps=60", "--save_freq=60", "--eval_freq=0",
           f"--output_dir={tmp_path / 'run'}"])
    policy = SD2AILPolicy.from_pretrained(tmp_path / "run/checkpoints/last/pretrained_model")
    assert policy.config.cpu_float32_linear == "onednn"
    assert {m.linear_backend for m in policy.modules() if hasattr(m, "linear_backend")} == {"onednn"}
