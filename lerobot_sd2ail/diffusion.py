"""A small DDPM over x = (s, a): noise schedule, noise predictor eps_phi, confidences and reverse sampling."""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext

import torch
from torch import Tensor, nn

from lerobot_sd2ail import internals
from lerobot_sd2ail.compilation import compiler_works
from lerobot_sd2ail.cpu_linear import Linear, linear


class _MishFunction(torch.autograd.Function):
    """mish(x) = x tanh(softplus(x)) = x - 2x / ((1 + e^x)^2 + 1): 5 memory passes, not torch's slow CPU kernel."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        u = torch.exp(x).add_(1.0).square_().add_(1.0)
        ctx.save_for_backward(x, u)
        return torch.addcdiv(x, x, u, value=-2.0)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        x, u = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph (gradient penalty): u again from x, so second derivatives are exact
            t = torch.tanh(nn.functional.softplus(x))
            return grad * (t + x * torch.sigmoid(x) * (1.0 - t * t))
        t = torch.reciprocal(u).mul_(-2.0).add_(1.0)  # tanh(softplus(x))
        return grad * (1.0 - t * t).mul_(torch.sigmoid(x)).mul_(x).add_(t)


class Mish(nn.Module):
    """Numerically equivalent to nn.Mish (inf-safe), ~8x faster forward on CPU; always computed in float32
    (bf16 matmul outputs under autocast are upcast first: CPU exp in bf16 is ~5x slower than in float32)."""

    def forward(self, x: Tensor) -> Tensor:
        if torch.compiler.is_compiling():  # inductor fuses this into one pass and derives its backward; e^x is
            x = x.float()  # capped at e^20, where mish(x) = x to float precision, so no inf reaches the gradient
            u = torch.exp(x.clamp(max=20.0)).add(1.0).square().add(1.0)
            return x - 2.0 * x / u
        if torch.is_grad_enabled() and x.requires_grad:
            return _MishFunction.apply(x)
        x = x.float()
        u = torch.exp(x).add_(1.0).square_().add_(1.0)
        return torch.addcdiv(x, x, u, value=-2.0)


class SinusoidalTimeEmbedding(nn.Module):
    """Transformer-style sinusoidal embedding of the integer diffusion step t."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        angles = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class NoisePredictor(nn.Module):
    """eps_phi(x_t, t) = MLP(cat(x_t, temb(t))): the reference's time-embedded Mish MLP (not a UNet).

    t takes only T values, so the first layer's time half plus its bias is a (T, hidden) table computed once per
    call: W [x_t; temb(t)] + b = W_x x_t + (W_t temb(t) + b) = [W_x, table^T] [x_t; onehot(t)]. Same parameters and
    result, less work per row; the one-hot form selects each row's table entry inside the matmul (that layer is 3x
    faster on CPU than with a gathered (rows, hidden) bias).
    """

    linear_backend: str = "aten"  # cpu_linear.set_backend: the first layer's products (the rest are Linear layers)

    def __init__(self, x_dim: int, steps: int, hidden_dim: int = 256, num_layers: int = 3, time_dim: int = 16):
        super().__init__()
        self.x_dim, self.steps = x_dim, steps
        self.time_mlp = nn.Sequential(
            SinusoidalTimeEmbedding(time_dim),
            Linear(time_dim, 2 * time_dim),
            Mish(),
            Linear(2 * time_dim, time_dim),
        )
        layers: list[nn.Module] = []
        in_dim = x_dim + time_dim
        for _ in range(num_layers):
            layers += [Linear(in_dim, hidden_dim), Mish()]
            in_dim = hidden_dim
        layers.append(Linear(hidden_dim, x_dim))
        self.mid = nn.Sequential(*layers)
        self.register_buffer("onehot", torch.eye(steps), persistent=False)

    def time_table(self) -> Tensor:
        """(T, hidden): the first layer's time half plus its bias, W_t temb(t) + b, for every step t."""
        first = self.mid[0]
        temb = self.time_mlp(torch.arange(self.steps, device=first.weight.device))
        return torch.addmm(first.bias, temb, first.weight[:, self.x_dim :].t())

    def forward(self, x_t: Tensor, t: Tensor | int, table: Tensor | None = None) -> Tensor:
        """Noise prediction for rows x_t at steps t (per-row steps, or one int for all rows)."""
        table = self.time_table() if table is None else table
        w_x = self.mid[0].weight[:, : self.x_dim]
        if isinstance(t, int):
            h = linear(x_t, w_x, table[t], self.linear_backend)
        else:
            rows = torch.cat([x_t, self.onehot.index_select(0, t)], 1)
            h = linear(rows, torch.cat([w_x.t(), table], 0).t(), None, self.linear_backend)
        return self.mid[1:](h)


def native_bf16(device: torch.device | str) -> bool:
    """Whether `device` runs bfloat16 matmuls natively (CUDA with bf16, or a CPU with AVX512-BF16/AMX)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":  # oneDNN also "supports" bf16 on plain AVX-512 by emulation, which is slower than fp32
        return torch.backends.mkldnn.is_available() and internals.cpu_has_native_bf16()
    return False


class GaussianDiffusion(nn.Module):
    """Linear-beta DDPM over T steps (t = 0 .. T-1 index beta_1 .. beta_T).

    `inference_dtype` (e.g. torch.bfloat16) autocasts the no-grad passes (all-T confidence, reverse sampling);
    the trained loss always runs in float32.
    """

    inference_dtype: torch.dtype | None = None

    def __init__(
        self,
        x_dim: int,
        action_slice: slice,
        steps: int = 10,
        beta_start: float = 1e-4,
        beta_end: float = 2e-2,
        hidden_dim: int = 256,
        num_layers: int = 3,
        time_dim: int = 16,
        obs_clip: float = 0.0,
    ):
        super().__init__()
        self.x_dim = x_dim
        self.steps = steps
        self.action_slice = action_slice
        self.obs_clip = obs_clip
        self.eps_model = NoisePredictor(x_dim, steps, hidden_dim, num_layers, time_dim)
        betas = torch.linspace(beta_start, beta_end, steps, dtype=torch.float64)
        alphas = 1.0 - betas
        alpha_bar = torch.cumprod(alphas, dim=0)
        alpha_bar_prev = torch.cat([torch.ones(1, dtype=torch.float64), alpha_bar[:-1]])
        schedule = {
            "betas": betas,
            "sqrt_alpha_bar": alpha_bar.sqrt(),
            "sqrt_one_minus_alpha_bar": (1.0 - alpha_bar).sqrt(),
            # posterior q(x_{t-1} | x_t, x_0) mean = c0 * x_0 + ct * x_t
            "posterior_c0": betas * alpha_bar_prev.sqrt() / (1.0 - alpha_bar),
            "posterior_ct": (1.0 - alpha_bar_prev) * alphas.sqrt() / (1.0 - alpha_bar),
            "posterior_variance": betas * (1.0 - alpha_bar_prev) / (1.0 - alpha_bar),  # beta~_t, as the reference
        }
        for name in ("betas", "sqrt_alpha_bar", "sqrt_one_minus_alpha_bar"):  # indexed per row by q_sample
            self.register_buffer(name, schedule[name].float(), persistent=False)
        self._floats = {name: value.float().tolist() for name, value in schedule.items()}  # scalars for sampling
        self._passes = self._eager_passes()

    def _inference(self) -> AbstractContextManager:
        if self.inference_dtype is None or torch.is_grad_enabled():
            return nullcontext()
        return torch.autocast(self.betas.device.type, dtype=self.inference_dtype)

    def q_sample(self, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps."""
        return self.sqrt_alpha_bar[t, None] * x0 + self.sqrt_one_minus_alpha_bar[t, None] * noise

    def train_confidence(self, x0: Tensor) -> Tensor:
        """Training-time D: one t ~ U{0..T-1} and one eps per sample, D = exp(-mean_j (eps_hat_j - eps_j)^2)."""
        t = torch.randint(0, self.steps, (x0.shape[0],), device=x0.device)
        noise = torch.randn_like(x0)
        return self._passes["train_confidence"](x0, t, noise)

    def _train_confidence(self, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        eps_hat = self.eps_model(self.q_sample(x0, t, noise), t)
        return torch.exp(-(eps_hat - noise).pow(2).mean(dim=-1))

    def confidence(self, x0: Tensor) -> Tensor:
        """D(s,a) = (1/T) sum_t exp(-L(s,a,t)), elementwise over dims, fresh eps per t, one batched pass."""
        n = x0.shape[0]
        t = torch.arange(self.steps, device=x0.device).repeat_interleave(n)
        x0_rep = x0.repeat(self.steps, 1)
        noise = torch.randn_like(x0_rep)
        return self._passes["confidence"](x0_rep, t, noise)

    def _confidence(self, x0_rep: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        with self._inference():
            eps_hat = self.eps_model(self.q_sample(x0_rep, t, noise), t)
        return torch.exp(-(eps_hat.float() - noise).pow(2)).view(self.steps, -1, self.x_dim).mean(dim=(0, 2))

    def sample(self, n: int, x0_start: Tensor | None = None) -> Tensor:
        """Ancestral reverse diffusion from N(0, I): x_{t-1} = mu(x_t, t) + sigma_t z with the posterior variance
        sigma_t^2 = beta~_t = beta_t (1 - abar_{t-1}) / (1 - abar_t) (the reference's choice; Ho et al.'s other one,
        beta_t, adds up to 5x more noise on the final steps at T = 10).

        `x0_start` (n rows): start instead from those rows noised to the last step, x_T = sqrt(abar_T) x_0 +
        sqrt(1 - abar_T) eps, the distribution the forward process ends in (N(0, I) only when abar_T ~ 0).
        Each x_0 prediction is clamped to the box the real (normalised) frames lie in: action dims to [-1, 1], and
        state dims to [-obs_clip, obs_clip] where obs_clip > 0. All noise (x_T, then z for t = T-1 .. 1) is drawn
        before the chain runs, in the order the chain uses it.
        """
        x_T = self.start(n, x0_start)
        z = [torch.randn_like(x_T) for _ in range(self.steps - 1)]
        return self._passes["reverse"](x_T, z)

    def start(self, n: int, x0_start: Tensor | None = None) -> Tensor:
        """x_T of the reverse chain: N(0, I), or `x0_start` noised to the last step."""
        x_T = torch.randn(n, self.x_dim, device=self.betas.device)
        if x0_start is None:
            return x_T
        return self.sqrt_alpha_bar[-1] * x0_start + self.sqrt_one_minus_alpha_bar[-1] * x_T

    def _reverse(self, x: Tensor, z: list[Tensor]) -> Tensor:
        f = self._floats
        obs_dims = slice(0, self.action_slice.start)
        with self._inference():  # one autocast region: parameters are cast once, not once per step
            table = self.eps_model.time_table()
            for step in reversed(range(self.steps)):
                eps_hat = self.eps_model(x, step, table).float()
                x0_hat = (x - f["sqrt_one_minus_alpha_bar"][step] * eps_hat) / f["sqrt_alpha_bar"][step]
                x0_hat[:, self.action_slice].clamp_(-1.0, 1.0)
                if self.obs_clip > 0:
                    x0_hat[:, obs_dims].clamp_(-self.obs_clip, self.obs_clip)
                x = torch.add(f["posterior_ct"][step] * x, x0_hat, alpha=f["posterior_c0"][step])
                if step > 0:
                    x = x.add(z[self.steps - 1 - step], alpha=math.sqrt(f["posterior_variance"][step]))
        return x

    def compile_passes(self, skip: tuple[str, ...] = ()) -> bool:
        """Run the confidence, training-confidence and reverse-sampling passes (but those in `skip`) through
        torch.compile: static shapes, one compilation per batch shape; the noise is still drawn eagerly, so they see
        the same samples. Returns False, leaving the eager passes, where torch.compile does not work on the device."""
        if not compiler_works(self.betas.device):
            return False
        eager = self._eager_passes()
        self._passes = {name: fn if name in skip else torch.compile(fn, dynamic=False) for name, fn in eager.items()}
        return True

    def _eager_passes(self) -> dict[str, Callable[..., Tensor]]:
        return {"confidence": self._confidence, "train_confidence": self._train_confidence, "reverse": self._reverse}
