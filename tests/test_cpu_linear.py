"""The oneDNN route of the float32 CPU linear layers (`cpu_float32_linear=onednn`) against torch's own products:
forward, both gradients, second derivatives, the compiled op; where it steps aside; how the models use it."""

import pytest
import torch
import torch.nn.functional as F

from lerobot_sd2ail.compilation import compiler_works
from lerobot_sd2ail.cpu_linear import MIN_MACS, ensemble_linear, linear, onednn_available, set_backend

pytestmark = pytest.mark.skipif(not onednn_available(), reason="this torch build has no oneDNN linear")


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


@pytest.mark.parametrize("weight_view", ["contiguous", "transposed", "column slice"])
@pytest.mark.parametrize("bias", [True, False])
def test_onednn_linear_and_its_gradients_match_float64(weight_view, bias):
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


def test_second_derivatives_go_through_the_onednn_route_as_through_torch():
    """A gradient-penalty-like loss, ||dD/dx||^2 with D a two-layer tanh net, differentiated again by the weights."""
    x, w1, b1 = _float32_leaves(*_inputs(256, 32, 64, "contiguous", True))
    w2 = torch.randn(64, 64, generator=torch.Generator().manual_seed(2)).requires_grad_()

    def penalty_grads(backend: str):
        d = linear(torch.tanh(linear(x, w1, b1, backend)), w2, None, backend).sum()
        (dx,) = torch.autograd.grad(d, x, create_graph=True)
        return torch.autograd.grad(dx.pow(2).sum(), [w1, b1, w2])

    for got, want in zip(penalty_grads("onednn"), penalty_grads("aten"), strict=True):
        assert (got - want).abs().max() <= 1e-5 * want.abs().max()


def test_the_route_steps_aside_for_small_products_autocast_and_other_dtypes(monkeypatch):
    """Bitwise torch's own result, and no oneDNN call, wherever the call would not pay or does not apply."""
    from lerobot_sd2ail import internals

    calls = []
    onednn_linear = internals.onednn_linear
    monkeypatch.setattr(internals, "onednn_linear", lambda *args: calls.append(args) or onednn_linear(*args))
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


def test_ensemble_linear_matches_the_batched_matmul():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(256, 14, generator=g).expand(2, -1, -1)  # the critics' shared (s, a) rows
    w, b = torch.randn(2, 14, 256, generator=g), torch.randn(2, 1, 256, generator=g)
    assert torch.equal(ensemble_linear(x, w, b, "aten"), torch.baddbmm(b, x, w))
    assert torch.allclose(ensemble_linear(x, w, b, "onednn"), torch.baddbmm(b, x, w), rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not compiler_works("cpu"), reason="torch.compile does not work here")
def test_the_compiled_op_matches_the_eager_route():
    """Inside torch.compile the route is a custom op with the same forward and backward."""
    from lerobot_sd2ail.cpu_linear import Linear

    layer = Linear(24, 256)
    set_backend(layer, "onednn")
    x = torch.randn(512, 24, generator=torch.Generator().manual_seed(4)).requires_grad_()

    def loss(v):
        return torch.tanh(layer(v)).pow(2).sum()

    eager = torch.autograd.grad(loss(x), [x, layer.weight, layer.bias])
    compiled_loss = torch.compile(loss, dynamic=False)(x)
    compiled = torch.autograd.grad(compiled_loss, [x, layer.weight, layer.bias])
    assert torch.allclose(compiled_loss, loss(x), rtol=1e-5)
    for got, want in zip(compiled, eager, strict=True):
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-4)


def test_the_aten_route_computes_the_noise_predictor_with_torchs_products_bit_for_bit():
    """eps_phi on the default route is exactly the time-table formula written with addmm / mm / nn.Linear."""
    from lerobot_sd2ail.diffusion import NoisePredictor

    torch.manual_seed(0)
    net = NoisePredictor(14, 10, hidden_dim=64)
    x, t = torch.randn(200, 14), torch.randint(0, 10, (200,))
    first = net.mid[0]
    temb = net.time_mlp(torch.arange(10))
    table = torch.addmm(first.bias, temb, first.weight[:, 14:].t())
    w_x = first.weight[:, :14].t()
    by_row = torch.cat([x, torch.eye(10)[t]], 1) @ torch.cat([w_x, table], 0)
    by_step = torch.addmm(table[3], x, w_x)
    mid = torch.nn.Sequential(*net.mid[1:])
    with torch.no_grad():
        assert torch.equal(net(x, t), mid(by_row)) and torch.equal(net(x, 3), mid(by_step))


def _policy(hopper_demos, **overrides):
    from conftest import DEMO_REPO_ID
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig

    settings = {"device": "cpu", "warmup_steps": 20, "expert_batch_size": 32, "num_generated_per_update": 64,
                "replay_capacity": 1000, "pseudo_to_real_ratio": 2}
    config = SD2AILConfig(**{**settings, **overrides})
    return make_policy(config, ds_meta=LeRobotDatasetMetadata(DEMO_REPO_ID, root=hopper_demos))


def test_the_policy_routes_every_network_as_configured(hopper_demos):
    def backends(**overrides) -> set[str]:
        return {m.backend for m in _policy(hopper_demos, **overrides).modules() if hasattr(m, "backend")}

    assert backends(cpu_float32_linear="onednn") == {"onednn"}
    assert backends() == {"aten"}


def test_a_seeded_run_learns_the_same_on_either_route(hopper_demos):
    """20 updates of the paper's network sizes from one seed: every logged loss and confidence agrees to 1e-5 (the
    routes differ in the last bits of each product, not in what is computed)."""
    from types import SimpleNamespace

    from lerobot_sd2ail.context import TrainContext

    logs = {}
    for backend in ("aten", "onednn"):
        torch.manual_seed(0)
        policy = _policy(hopper_demos, cpu_float32_linear=backend)
        policy.train_context = TrainContext(40, 0, None, None, None, {}, None, 1, 0, SimpleNamespace())  # seed 0
        optimizer = torch.optim.Adam(policy.get_optim_params())
        logs[backend] = []
        for _ in range(40):
            loss, metrics = policy.forward({})
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            policy.update()
            logs[backend].append({k: float(v) for k, v in metrics.items() if k.startswith(("loss", "d_"))})
    updated = [(a, o) for a, o in zip(logs["aten"], logs["onednn"], strict=True) if "loss_critic" in a]
    assert len(updated) >= 20
    for aten, onednn in updated:
        assert aten.keys() == onednn.keys()
        for key, value in aten.items():
            assert onednn[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key


@pytest.mark.slow
@pytest.mark.skipif(not compiler_works("cpu"), reason="torch.compile does not work here")
def test_compiled_passes_on_the_onednn_route_compute_what_the_eager_default_passes_do():
    """All-T confidence, reverse samples, training confidence and its gradients at routed sizes (256 hidden units)."""
    from test_device import passes

    from lerobot_sd2ail.diffusion import GaussianDiffusion

    torch.manual_seed(0)
    diffusion = GaussianDiffusion(14, slice(11, 14), hidden_dim=256)
    x = torch.randn(512, 14) * 3.0
    eager = passes(diffusion, x)
    set_backend(diffusion, "onednn")
    assert diffusion.compile_passes()
    for e, c in zip(eager, passes(diffusion, x), strict=True):
        torch.testing.assert_close(c, e, rtol=1e-4, atol=1e-5)


def test_lerobot_train_runs_on_the_onednn_route_and_its_checkpoint_keeps_it(hopper_demos, tmp_path):
    from test_train import TINY, data_args, train

    from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy

    routed = ["--policy.agent_batch_size=256", "--policy.disc_hidden_dim=256", "--policy.cpu_float32_linear=onednn"]
    train([*TINY, *data_args(hopper_demos), *routed, "--steps=60", "--save_freq=60", "--eval_freq=0",
           f"--output_dir={tmp_path / 'run'}"])
    policy = SD2AILPolicy.from_pretrained(tmp_path / "run/checkpoints/last/pretrained_model")
    assert policy.config.cpu_float32_linear == "onednn"
    assert {m.backend for m in policy.modules() if hasattr(m, "backend")} == {"onednn"}
