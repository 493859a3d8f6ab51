"""Training on --policy.device: every buffer, sum tree and RNG stream lives where the policy does; checkpoints cross
devices; the optional torch.compile of the diffusion passes computes what the eager passes do, or falls back."""

import os
import subprocess
import sys

import pytest
import torch
from test_policy import make, train_steps
from torch import Tensor

from lerobot_sd2ail.diffusion import GaussianDiffusion
from lerobot_sd2ail.run_state import RunRNG

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
DEVICES = ["cpu", pytest.param("cuda", marks=CUDA)]


def run_tensors(run) -> dict[str, Tensor]:
    """Every tensor an online run trains from: agent replay, expert and pseudo-expert buffers with their trees."""
    tensors = {"replay.rows": run.replay.rows}
    named = [(f"expert{k}", b) for k, b in enumerate(run.experts.buffers)] + [("pseudo", run.pseudo)]
    for name, buf in named:
        tensors.update({f"{name}.data": buf.data, f"{name}.info": buf.info, f"{name}.tree": buf.tree.sums,
                        f"{name}.max_priority": buf.max_priority})
    return tensors


@pytest.mark.parametrize("device", DEVICES)
def test_every_training_tensor_lives_on_the_policy_device(hopper_demos, device):
    policy = make(hopper_demos, device=device, log_freq=5)  # log steps run the analyses on the device too
    _, metrics = train_steps(policy, 30)
    run = policy.online_run
    assert run.updates == 11 and len(run.pseudo) > 0 and len(run.replay) == 30  # lerobot step 30: a log step
    placed = {**run_tensors(run), **dict(policy.named_parameters()), **dict(policy.named_buffers())}
    wrong = {name: str(t.device) for name, t in placed.items() if t.device.type != device}
    assert not wrong  # on the CPU this holds whatever the code does: the cuda case is the placement check
    assert all(isinstance(v, float | int) for v in metrics.values()), metrics  # logged values are host numbers
    assert {"fd_pseudo_real", "reward_env_corr", "loss_discriminator"} <= metrics.keys()


def test_a_state_written_on_one_kind_of_device_is_refused_on_another():
    cpu_state = RunRNG.seeded(0, "cpu").state_dict()
    on_gpu = RunRNG(torch.Generator().get_state(), torch.device("cuda"), torch.zeros(16, dtype=torch.uint8))
    with pytest.raises(ValueError, match="written by a run on the CPU; this run is on cuda: resume on the same kind"):
        on_gpu.load_state_dict(cpu_state)
    with pytest.raises(ValueError, match="written by a run on an accelerator; this run is on cpu"):
        RunRNG.seeded(0, "cpu").load_state_dict({**cpu_state, "rng_state_accelerator": torch.zeros(16)})


def test_the_run_rng_leaves_the_global_stream_untouched_and_continues_its_own():
    rng = RunRNG.seeded(5, "cpu")
    outer = torch.get_rng_state()
    with rng.active():
        first = torch.rand(3)
    assert torch.equal(torch.get_rng_state(), outer)
    with rng.active():
        second = torch.rand(3)
    reference = torch.Generator().manual_seed(5)
    assert torch.equal(torch.cat([first, second]), torch.rand(6, generator=reference))


@CUDA
def test_a_gpu_checkpoint_evaluates_on_the_cpu_and_resumes_on_the_gpu(hopper_demos, tmp_path):
    """Resumed on the GPU, a run holds the weights, buffers and counters of the uninterrupted one (floats to 1e-5);
    lerobot-eval of its checkpoint on the CPU scores what the policy loaded on the CPU earns in a plain gym env."""
    from test_resume import assert_same_run_state
    from test_train import TINY, assert_eval_matches_plain_gym, data_args, train

    gpu = [a.replace("--policy.device=cpu", "--policy.device=cuda") for a in TINY]
    common = [*gpu, *data_args(hopper_demos), "--save_freq=60", "--eval_freq=0"]
    train([*common, "--steps=120", f"--output_dir={tmp_path / 'straight'}"])
    train([*common, "--steps=60", f"--output_dir={tmp_path / 'split'}"])
    config = tmp_path / "split/checkpoints/last/pretrained_model/train_config.json"
    train([f"--config_path={config}", "--resume=true", "--steps=120"])
    assert_same_run_state(tmp_path / "straight/checkpoints/000120", tmp_path / "split/checkpoints/000120", atol=1e-5)
    assert_eval_matches_plain_gym(tmp_path / "straight/checkpoints/last/pretrained_model", tmp_path / "eval")


def small_diffusion() -> GaussianDiffusion:
    torch.manual_seed(0)
    return GaussianDiffusion(5, slice(3, 5), hidden_dim=32)


def passes(diffusion: GaussianDiffusion, x: Tensor) -> tuple[Tensor, ...]:
    """Each pass under one seed: all-T confidence, reverse samples, training confidence and its gradients."""
    diffusion.zero_grad()
    with torch.no_grad():
        torch.manual_seed(1)
        confidence = diffusion.confidence(x)
        torch.manual_seed(2)
        samples = diffusion.sample(64)
    torch.manual_seed(3)
    d_train = diffusion.train_confidence(x)
    d_train.sum().backward()
    return confidence, samples, d_train.detach(), *(p.grad.clone() for p in diffusion.parameters())


@pytest.mark.slow
def test_compiled_passes_compute_what_the_eager_passes_do():
    diffusion, x = small_diffusion(), torch.randn(48, 5) * 3.0
    eager = passes(diffusion, x)
    assert diffusion.compile_passes()
    compiled = passes(diffusion, x)
    for e, c in zip(eager, compiled, strict=True):
        torch.testing.assert_close(c, e, rtol=1e-4, atol=1e-5)


def test_without_a_cxx_compiler_the_passes_stay_eager(tmp_path):
    """Inductor without a working C++ compiler: compile_passes says so once and the passes run eagerly."""
    script = ("from lerobot_sd2ail.diffusion import GaussianDiffusion\n"
              "import torch\n"
              "d = GaussianDiffusion(5, slice(3, 5), hidden_dim=8)\n"
              "print('compiled', d.compile_passes(), d._passes == d._eager_passes())\n"
              "print(d.sample(4).shape)\n")
    env = {**os.environ, "CXX": str(tmp_path / "no-such-compiler"), "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "compiled False True" in out.stdout and "torch.Size([4, 5])" in out.stdout
    assert "torch.compile does not work on cpu" in out.stderr and "C++ compiler" in out.stderr
