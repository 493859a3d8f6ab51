"""Every validation error of SD2AILConfig and MujocoEnv, and the values at the edge of each range that are accepted."""

import json
import math

import pytest
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode

from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.envs import MujocoEnv
from lerobot_sd2ail.errors import ConfigError, HubError, InputError, SD2AILError, plugin_error_in_chain

INT = "must be an integer >= {}, got {}"
NUM = "must be a finite number in {}, got {}"

REPO_ID_RULES = (" or '-', '_', '.', '--' and '..' are forbidden, '-' and '.' cannot start or end the name, max "
                 "length is 96")  # huggingface_hub's rule, checked before training (lerobot-train pushes after it)
REFUSED = [
    ({"reward_source": "expert"}, "reward_source must be one of ('discriminator', 'env'), got 'expert'"),
    ({"discriminator_type": "cnn"}, "discriminator_type must be one of ('diffusion', 'mlp'), got 'cnn'"),
    ({"disc_inference_precision": "fp16"},
     "disc_inference_precision must be one of ('auto', 'bfloat16', 'float32'), got 'fp16'"),
    ({"cpu_float32_linear": "mkl"}, "cpu_float32_linear must be one of ('aten', 'onednn'), got 'mkl'"),
    ({"synthesis_start": "zeros"}, "synthesis_start must be one of ('noise', 'experts'), got 'zeros'"),
    ({"fallen_tail_steps": 50}, "fallen_tail_steps must be >= 0 and needs ignore_terminations=true, got 50"),
    ({"fallen_tail_steps": -1, "ignore_terminations": True},
     "fallen_tail_steps must be >= 0 and needs ignore_terminations=true, got -1"),
    ({"diffusion_steps": 0}, "diffusion_steps " + INT.format(1, 0)),
    ({"disc_hidden_dim": 0}, "disc_hidden_dim " + INT.format(1, 0)),
    ({"disc_num_layers": 0}, "disc_num_layers " + INT.format(1, 0)),
    ({"time_embed_dim": 0}, "time_embed_dim " + INT.format(2, 0)),
    ({"time_embed_dim": 15}, "time_embed_dim must be even (sin and cos halves), got 15"),
    ({"num_generated_per_update": 0}, "num_generated_per_update " + INT.format(1, 0)),
    ({"pseudo_buffer_capacity": 0}, "pseudo_buffer_capacity " + INT.format(1, 0)),
    ({"pseudo_to_real_ratio": 0}, "pseudo_to_real_ratio " + INT.format(1, 0)),
    ({"expert_batch_size": 0}, "expert_batch_size " + INT.format(1, 0)),
    ({"agent_batch_size": -2}, "agent_batch_size " + INT.format(1, -2)),
    ({"replay_capacity": 1}, "replay_capacity " + INT.format(2, 1)),
    ({"warmup_steps": -1}, "warmup_steps " + INT.format(0, -1)),
    ({"env_steps_per_update": 0}, "env_steps_per_update " + INT.format(1, 0)),
    ({"disc_updates_every": 0}, "disc_updates_every " + INT.format(1, 0)),
    ({"log_freq": -1}, "log_freq " + INT.format(0, -1)),
    ({"eta_anneal_steps": 0}, "eta_anneal_steps must be an integer >= 1 (or unset), got 0"),
    ({"torch_threads": 0}, "torch_threads must be an integer >= 1 (or unset), got 0"),
    ({"bc_anneal_steps": 0}, "bc_anneal_steps " + INT.format(1, 0)),
    ({"bc_weight": -1.0}, "bc_weight " + NUM.format("[0, inf)", -1.0)),
    ({"bc_loss": "l1"}, "bc_loss must be one of ('nll', 'mse'), got 'l1'"),
    ({"normalization_mapping": {"STATE": NormalizationMode.MEAN_STD, "ACTION": NormalizationMode.IDENTITY}},
     "normalization_mapping must be IDENTITY for every feature type, got STATE=MEAN_STD: SD2AIL normalises "
     "observations and maps actions inside the model (see normalize_observations)"),
    ({"reward_form": "airl"}, "reward_form must be one of ('softplus', 'logit'), got 'airl'"),
    ({"obs_std_floor": 0.0}, "obs_std_floor " + NUM.format("(0, inf)", 0.0)),
    ({"obs_clip": -1.0}, "obs_clip " + NUM.format("[0, inf)", -1.0)),
    ({"beta_start": 0.0}, "beta_start " + NUM.format("(0, 1)", 0.0)),
    ({"beta_end": 1.0}, "beta_end " + NUM.format("(0, 1)", 1.0)),
    ({"beta_start": 0.05, "beta_end": 0.02}, "need 0 < beta_start < beta_end < 1, got 0.05, 0.02"),
    ({"disc_lr": -1e-4}, "disc_lr " + NUM.format("(0, inf)", -1e-4)),
    ({"gradient_penalty_weight": -0.1}, "gradient_penalty_weight " + NUM.format("[0, inf)", -0.1)),
    ({"reward_eps": 0.5}, "reward_eps " + NUM.format("(0, 0.5)", 0.5)),
    ({"reward_scale": 0.0}, "reward_scale " + NUM.format("(0, inf)", 0.0)),
    ({"tau_init": 1.5}, "tau_init " + NUM.format("[0, 1]", 1.5)),
    ({"zeta": -1.0}, "zeta " + NUM.format("[0, inf)", -1.0)),
    ({"eta_start": -0.1}, "eta_start " + NUM.format("[0, 1]", -0.1)),
    ({"eta_end": 2.0}, "eta_end " + NUM.format("[0, 1]", 2.0)),
    ({"priority_eps": 0.0}, "priority_eps " + NUM.format("(0, 1]", 0.0)),
    ({"actor_lr": 0.0}, "actor_lr " + NUM.format("(0, inf)", 0.0)),
    ({"critic_lr": math.inf}, "critic_lr " + NUM.format("(0, inf)", math.inf)),
    ({"temperature_lr": math.nan}, "temperature_lr " + NUM.format("[0, inf)", math.nan)),
    ({"discount": 1.01}, "discount " + NUM.format("[0, 1]", 1.01)),
    ({"polyak_tau": 0.0}, "polyak_tau " + NUM.format("(0, 1]", 0.0)),
    ({"polyak_tau": math.nan}, "polyak_tau " + NUM.format("(0, 1]", math.nan)),
    ({"init_temperature": 0.0}, "init_temperature " + NUM.format("(0, inf)", 0.0)),
    ({"target_entropy_scale": math.nan}, "target_entropy_scale " + NUM.format("(-inf, inf)", math.nan)),
    ({"log_std_min": -math.inf}, "log_std_min " + NUM.format("(-inf, inf)", -math.inf)),
    ({"log_std_max": math.nan}, "log_std_max " + NUM.format("(-inf, inf)", math.nan)),
    ({"log_std_min": 2.0, "log_std_max": -2.0}, "need log_std_min < log_std_max, got 2.0, -2.0"),
    ({"actor_mean_reg": -1e-3}, "actor_mean_reg " + NUM.format("[0, inf)", -1e-3)),
    ({"actor_log_std_reg": -1e-3}, "actor_log_std_reg " + NUM.format("[0, inf)", -1e-3)),
    ({"disc_betas": (0.9, 1.0)}, "disc_betas must be two Adam betas in [0, 1), got [0.9, 1.0]"),
    ({"sac_betas": (-0.1, 0.999)}, "sac_betas must be two Adam betas in [0, 1), got [-0.1, 0.999]"),
    ({"sac_betas": (0.9,)}, "sac_betas must be two Adam betas in [0, 1), got [0.9]"),
    ({"actor_hidden_dims": []}, "actor_hidden_dims must be a non-empty list of layer widths >= 1, got []"),
    ({"critic_hidden_dims": [256, 0]},
     "critic_hidden_dims must be a non-empty list of layer widths >= 1, got [256, 0]"),
    ({"expert_episodes": []}, "expert_episodes must be a non-empty list of episode indices >= 0 (or unset), got []"),
    ({"expert_episodes": [0, -1]},
     "expert_episodes must be a non-empty list of episode indices >= 0 (or unset), got [0, -1]"),
    ({"action_low": [-1.0]}, "action_low and action_high are set together (they are the env's action bounds)"),
    ({"action_low": [-1.0, 1.0], "action_high": [1.0, 1.0]},
     "action_low must be below action_high in every dim, got [-1.0, 1.0] and [1.0, 1.0]"),
    ({"action_low": [-1.0], "action_high": [1.0, 1.0]},
     "action_low must be below action_high in every dim, got [-1.0] and [1.0, 1.0]"),
    ({"pseudo_export": True, "use_pseudo_experts": False},
     "pseudo_export needs pseudo-experts (a diffusion discriminator with use_pseudo_experts=true)"),
    ({"pseudo_seed_dataset": "x/y", "discriminator_type": "mlp"},
     "pseudo_seed_dataset needs pseudo-experts (a diffusion discriminator with use_pseudo_experts=true)"),
    ({"pseudo_export_repo_id": "user/x", "push_to_hub": False},
     "pseudo_export_repo_id is pushed with the model at the end of training: needs push_to_hub"),
    ({"actor_ema_tau": 1.5}, "actor_ema_tau " + NUM.format("[0, 1]", 1.5)),
    ({"eval_actor": "average"}, "eval_actor must be one of ('ema', 'online'), got 'average'"),
    ({"env_task_kwargs": {"max_episode_steps": 100}}, "env_task_kwargs={'max_episode_steps': 100}: max_episode_steps "
     "is gym.make's time limit, not a task kwarg (lerobot-train's --env.episode_length sets it)"),
    ({"actor_ema_tau": 0.01, "behavior_cloning": True},
     "actor_ema_tau averages the SAC actor over its updates: the BC row (behavior_cloning) has none of them"),
    ({"repo_id": "user/my model"}, f"repo_id: Repo id must use alphanumeric chars{REPO_ID_RULES}: 'user/my model'."),
    ({"repo_id": "user/m", "pseudo_export_repo_id": "a/b/c"},
     "pseudo_export_repo_id: Repo id must be in the form 'repo_name' or 'namespace/repo_name': 'a/b/c'. Use "
     "`repo_type` argument if needed."),
]


@pytest.mark.parametrize("overrides, message", REFUSED, ids=[str(o) for o, _ in REFUSED])
def test_a_config_value_out_of_range_is_one_config_error(overrides: dict, message: str):
    with pytest.raises(ConfigError) as raised:
        SD2AILConfig(device="cpu", **overrides)
    assert str(raised.value) == message
    assert isinstance(raised.value, ValueError) and plugin_error_in_chain(raised.value) is raised.value


ACCEPTED = [{"warmup_steps": 0}, {"log_freq": 0}, {"tau_init": 0.0}, {"tau_init": 1.0}, {"polyak_tau": 1.0},
            {"discount": 0.0}, {"discount": 1.0}, {"priority_eps": 1.0}, {"gradient_penalty_weight": 0.0},
            {"zeta": 0.0}, {"eta_start": 0.0, "eta_end": 0.0}, {"disc_betas": (0.0, 0.0)}, {"time_embed_dim": 2},
            {"eta_anneal_steps": None, "torch_threads": None}, {"target_entropy_scale": -3.0},
            {"action_low": [-2.0, -1.0], "action_high": [2.0, 0.5]}, {"expert_episodes": [0]},
            {"actor_ema_tau": 0.0}, {"actor_ema_tau": 1.0}]


@pytest.mark.parametrize("overrides", ACCEPTED, ids=[str(o) for o in ACCEPTED])
def test_values_at_the_edge_of_each_range_are_accepted(overrides: dict):
    config = SD2AILConfig(device="cpu", **overrides)
    assert all(getattr(config, k) == v or (isinstance(v, tuple) and list(getattr(config, k)) == list(v))
               for k, v in overrides.items())


@pytest.mark.parametrize("overrides, message", [
    ({"task": None}, "--env.task is required for --env.type=mujoco (e.g. Hopper-v5)"),
    ({"task": "Hopper-v99"}, "unknown task 'Hopper-v99': not a registered Gymnasium environment"),
    ({"fps": -1}, "--env.fps must be >= 0, got -1"),
    ({"render_every": -1}, "--env.render_every must be >= 0, got -1"),
    ({"render_width": 0}, "--env.render_width must be >= 1, got 0"),
    ({"render_height": -3}, "--env.render_height must be >= 1, got -3"),
    ({"episode_length": 0}, "--env.episode_length must be >= 1 (or unset: the task's own limit), got 0"),
    ({"task_kwargs": {"bogus": 1}}, "Hopper-v5 does not accept --env.task_kwargs={'bogus': 1}: "),
    ({"task_kwargs": {"xml_file": "nope.xml"}}, "Hopper-v5 does not accept --env.task_kwargs={'xml_file': "
                                                "'nope.xml'}: "),
    ({"task_kwargs": {"frame_skip": 0}}, "Hopper-v5 does not accept --env.task_kwargs={'frame_skip': 0}: "),
    ({"task_kwargs": {"xml_file": __file__}}, f"Hopper-v5 does not accept --env.task_kwargs={{'xml_file': "
                                              f"'{__file__}'}}: XML parse error "),
    ({"task_kwargs": {"ctrl_cost_weight": "x"}}, "Hopper-v5 does not accept --env.task_kwargs={'ctrl_cost_weight': "
                                                 "'x'}: "),  # fails at the first step, not when the env is made
    ({"task_kwargs": {"render_mode": "rgb_array"}}, "--env.task_kwargs={'render_mode': 'rgb_array'}: render_mode is "
                                                    "set by the env's own rendering, not a task kwarg"),
    ({"task_kwargs": {"max_episode_steps": 100}}, "--env.task_kwargs={'max_episode_steps': 100}: max_episode_steps is "
                                                  "gym.make's time limit, not a task kwarg (set --env.episode_length)"),
])
def test_env_config_errors(overrides: dict, message: str):
    with pytest.raises(InputError) as raised:
        MujocoEnv(**overrides)
    assert str(raised.value).startswith(message) and "\n" not in str(raised.value)  # MuJoCo's own are multi-line


def test_the_input_error_is_found_through_chained_wrappers():
    """What lerobot's parser (draccus) does to an error raised while a config is built: wrap it, twice."""
    try:
        try:
            try:
                SD2AILConfig(device="cpu", warmup_steps=-1)
            except ValueError as e:
                raise RuntimeError("Couldn't instantiate class SD2AILConfig using the given arguments.") from e
        except RuntimeError as e:
            raise KeyError("`policy`: Could not decode the value into any of the given types") from e
    except KeyError as outer:
        found = plugin_error_in_chain(outer)
    assert isinstance(found, ConfigError) and str(found) == "warmup_steps must be an integer >= 0, got -1"
    assert plugin_error_in_chain(KeyError("not ours")) is None


@pytest.mark.parametrize(("error", "code"), [(ConfigError("a bad option"), 2), (HubError("cannot push"), 1)])
def test_the_cli_prints_any_plugin_error_as_one_line_with_its_exit_status(error, code, monkeypatch, capsys):
    from lerobot_sd2ail import cli

    def failing(args) -> int:
        raise error

    monkeypatch.setattr(cli, "run_push", failing)
    assert cli.main(["push", "--root", "nowhere", "--repo-id", "user/x"]) == code
    assert capsys.readouterr().err == f"error: {error}\n"
    assert isinstance(error, SD2AILError) and plugin_error_in_chain(RuntimeError("wrapped")) is None


@pytest.mark.parametrize("push_to_hub, saved, pushes", [(None, None, True), (False, False, False)])
def test_a_saved_push_to_hub_that_followed_repo_id_follows_a_new_repo_id(tmp_path, push_to_hub, saved, pushes):
    """Without a repo id push_to_hub resolves to false; saved unset, fine-tuning with --policy.repo_id pushes (an
    explicit false stays false)."""
    config = SD2AILConfig(device="cpu", push_to_hub=push_to_hub)
    assert config.push_to_hub is False
    config.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["push_to_hub"] is saved
    assert config.push_to_hub is False  # saving leaves the live config as it was
    again = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--repo_id=me/hopper-finetuned"])
    assert again.push_to_hub is pushes
    assert PreTrainedConfig.from_pretrained(tmp_path).push_to_hub is False
