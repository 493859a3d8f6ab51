"""Each private part of lerobot, gymnasium and torch that `lerobot_sd2ail/internals.py` relies on is still there.

A failure names the release the code was written for, the one installed, and the function to update."""

import inspect
from pathlib import Path

import gymnasium as gym
import lerobot
import pytest
import torch

from lerobot_sd2ail import internals


def moved(what: str, package: str, version: str, function: str) -> str:
    written = internals.WRITTEN_FOR[package]
    return (f"{what}: written for {package} {written}, {package} {version} is installed; update "
            f"lerobot_sd2ail/internals.py:{function}")


def _locals_of(function) -> set[str]:
    return set(inspect.unwrap(function).__code__.co_varnames)


def test_lerobot_train_keeps_its_config_evaluation_and_loop_state_in_the_locals_read():
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.scripts import lerobot_train

    train = inspect.unwrap(lerobot_train.train)
    names = _locals_of(lerobot_train.train)
    missing = ({"cfg", "eval_info", *internals.TRAIN_LOOP_LOCALS} - names)
    assert not missing, moved(f"lerobot_train.train has no locals {sorted(missing)}", "lerobot", lerobot.__version__,
                              "train_pipeline_config / train_loop_eval_info / train_loop_locals")
    annotation = inspect.signature(train).parameters["cfg"].annotation
    assert annotation in (TrainPipelineConfig, "TrainPipelineConfig"), moved(
        f"lerobot_train.train's cfg is {annotation}", "lerobot", lerobot.__version__, "train_pipeline_config")


def test_lerobot_eval_keeps_its_config_in_the_local_read():
    from lerobot.scripts import lerobot_eval

    assert "cfg" in _locals_of(lerobot_eval.eval_main), moved(
        "lerobot_eval.eval_main has no local cfg", "lerobot", lerobot.__version__, "caller_env_config")


def test_the_caller_frame_readers_find_what_they_look_for():
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_sd2ail.envs import MujocoEnv

    def training_loop() -> tuple:
        cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/x"), env=MujocoEnv(task="Hopper-v5"))  # noqa: F841
        optimizer, preprocessor, postprocessor, step = object(), object(), object(), 7  # noqa: F841 (read by frame)
        eval_info = {"overall": {}}  # noqa: F841 (read by frame)
        return deeper()

    def deeper() -> tuple:
        return (internals.train_pipeline_config(), internals.caller_env_config(), internals.train_loop_eval_info(),
                internals.train_loop_locals())

    assert deeper() == (None, None, None, None)  # outside lerobot-train
    found, env, info, loop = training_loop()
    assert isinstance(found, TrainPipelineConfig) and env is found.env and info == {"overall": {}}
    assert loop["step"] == 7 and loop["lr_scheduler"] is None


def test_lerobots_loading_hook_has_the_signature_the_strict_loader_replaces():
    from lerobot.policies.pretrained import PreTrainedPolicy

    hook = getattr(PreTrainedPolicy, "_load_as_safetensor", None)
    assert hook is not None, moved("PreTrainedPolicy._load_as_safetensor is gone", "lerobot", lerobot.__version__,
                                   "loads_with")
    params = list(inspect.signature(hook).parameters)
    assert params == ["model", "model_file", "map_location", "strict"], moved(
        f"PreTrainedPolicy._load_as_safetensor takes {params}", "lerobot", lerobot.__version__, "loads_with")
    assert "_load_as_safetensor" in inspect.getsource(PreTrainedPolicy.from_pretrained), moved(
        "PreTrainedPolicy.from_pretrained no longer calls _load_as_safetensor", "lerobot", lerobot.__version__,
        "loads_with")


def test_lerobots_episode_writer_still_embeds_images_through_the_replaced_function():
    from lerobot.datasets import lerobot_dataset

    assert callable(getattr(lerobot_dataset, "embed_images", None)), moved(
        "lerobot.datasets.lerobot_dataset.embed_images is gone", "lerobot", lerobot.__version__,
        "without_image_embedding")
    original = lerobot_dataset.embed_images
    with internals.without_image_embedding():
        assert lerobot_dataset.embed_images("rows") == "rows"
    assert lerobot_dataset.embed_images is original


def test_gymnasiums_time_limit_clock_is_read_and_set():
    env = gym.make("Hopper-v5")
    env.reset(seed=0)
    for _ in range(3):
        env.step(env.action_space.sample())
    assert internals.elapsed_steps(env) == 3, moved("TimeLimit._elapsed_steps does not count steps", "gymnasium",
                                                    gym.__version__, "elapsed_steps")
    internals.set_elapsed_steps(env, 999)
    *_, truncated, _ = env.step(env.action_space.sample())
    assert truncated, moved("setting TimeLimit._elapsed_steps does not move the episode clock", "gymnasium",
                            gym.__version__, "set_elapsed_steps")
    env.close()


def test_torchs_cpu_bf16_probes_exist():
    missing = [probe for probe in internals.CPU_BF16_PROBES if not callable(getattr(torch.cpu, probe, None))]
    assert not missing, moved(f"torch.cpu has no {missing}", "torch", torch.__version__, "cpu_has_native_bf16")
    assert isinstance(internals.cpu_has_native_bf16(), bool)


def test_torchs_onednn_linear_computes_x_w_transpose_plus_b_on_strided_tensors():
    if not torch.backends.mkldnn.is_available():
        pytest.skip("a build without oneDNN: the model warns and keeps torch's products")
    assert internals.has_onednn_linear(), moved("torch.ops.mkldnn has no _linear_pointwise", "torch",
                                                torch.__version__, "onednn_linear")
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(64, 24, generator=g), torch.randn(24, 32, generator=g).t(), torch.randn(32, generator=g)
    for bias in (b, None):
        want = x.double() @ w.double().t() + (0 if bias is None else bias.double())
        assert torch.allclose(internals.onednn_linear(x, w, bias).double(), want, atol=1e-4), moved(
            "mkldnn._linear_pointwise no longer computes x W^T + b", "torch", torch.__version__, "onednn_linear")


def test_lerobot_train_names_the_checkpoint_policy_folder_as_read(tmp_path: Path):
    from lerobot.utils import constants

    assert getattr(constants, "PRETRAINED_MODEL_DIR", None) == internals.PRETRAINED_MODEL_DIR, moved(
        "lerobot.utils.constants.PRETRAINED_MODEL_DIR changed", "lerobot", lerobot.__version__, "PRETRAINED_MODEL_DIR")
    checkpoint = tmp_path / "000100"
    (checkpoint / internals.PRETRAINED_MODEL_DIR).mkdir(parents=True)
    assert internals.policy_dir(checkpoint) == checkpoint / "pretrained_model"
    assert internals.policy_dir(tmp_path / "elsewhere") == tmp_path / "elsewhere"
    assert internals.is_training_checkpoint(checkpoint / "pretrained_model")
    assert not internals.is_training_checkpoint(tmp_path / "my_model")


def test_no_other_module_touches_these_internals():
    """The private names of lerobot, gymnasium and torch appear in `internals.py` only."""
    import re

    package = Path(internals.__file__).parent
    private = re.compile(r"_getframe|f_locals|f_back|\._elapsed_steps|torch\.cpu\._is|embed_images|_load_as_safetensor"
                         r"|_linear_pointwise"
                         r"|[\"'/]pretrained_model[\"'/]")
    found = [f"{path.name}:{number}" for path in sorted(package.rglob("*.py")) if path.name != "internals.py"
             for number, line in enumerate(path.read_text().splitlines(), 1) if private.search(line)]
    assert not found, f"lerobot/gymnasium/torch internals outside lerobot_sd2ail/internals.py: {found}"
