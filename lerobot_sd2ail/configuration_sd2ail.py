"""SD2AILConfig: every field of SD2AIL (Li et al., 2025) with the paper symbol it implements.

Defaults follow the paper where it is explicit and the reference code (positron-lpc/SD2AIL) where it is silent.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from huggingface_hub.errors import HFValidationError
from huggingface_hub.utils import validate_repo_id
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.optim.optimizers import AdamConfig, OptimizerConfig, OptimizerParams
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_sd2ail import internals
from lerobot_sd2ail.cpu_linear import LINEAR_BACKENDS
from lerobot_sd2ail.envs import make_option_in
from lerobot_sd2ail.errors import ConfigError
from lerobot_sd2ail.preflight import check_dataset_selection

REWARD_SOURCES = ("discriminator", "env")
INFERENCE_PRECISIONS = ("auto", "bfloat16", "float32")
DISCRIMINATOR_TYPES = ("diffusion", "mlp")
SYNTHESIS_STARTS = ("noise", "experts")
BC_LOSSES = ("nll", "mse")
EVAL_ACTORS = ("ema", "online")  # which actor acts in evaluation when actor_ema_tau > 0
REWARD_FORMS = ("softplus", "logit")  # r = -log(1 - D) (paper); r = log D - log(1 - D) (AIRL's form)
COMPILE_MIN_STEPS = 20_000  # compile_model=None compiles runs of at least this many lerobot-train --steps

# every numeric option and its range; None: the option may be unset (replay_capacity: updates start at 2 rows)
MIN_INTS = {
    "diffusion_steps": 1, "disc_hidden_dim": 1, "disc_num_layers": 1, "time_embed_dim": 2,
    "num_generated_per_update": 1, "pseudo_buffer_capacity": 1, "pseudo_to_real_ratio": 1, "expert_batch_size": 1,
    "agent_batch_size": 1, "replay_capacity": 2, "warmup_steps": 0, "env_steps_per_update": 1,
    "disc_updates_every": 1, "log_freq": 0, "eta_anneal_steps": 1, "torch_threads": 1,
    "bc_anneal_steps": 1,
}
INTERVALS = {
    "obs_std_floor": "(0, inf)", "beta_start": "(0, 1)", "beta_end": "(0, 1)", "disc_lr": "(0, inf)",
    "gradient_penalty_weight": "[0, inf)", "reward_eps": "(0, 0.5)", "reward_scale": "(0, inf)", "tau_init": "[0, 1]",
    "zeta": "[0, inf)", "eta_start": "[0, 1]", "eta_end": "[0, 1]", "priority_eps": "(0, 1]", "actor_lr": "(0, inf)",
    "critic_lr": "(0, inf)", "temperature_lr": "[0, inf)", "discount": "[0, 1]", "polyak_tau": "(0, 1]",
    "init_temperature": "(0, inf)", "target_entropy_scale": "(-inf, inf)", "log_std_min": "(-inf, inf)",
    "log_std_max": "(-inf, inf)", "actor_mean_reg": "[0, inf)", "actor_log_std_reg": "[0, inf)",
    "bc_weight": "[0, inf)", "obs_clip": "[0, inf)", "actor_ema_tau": "[0, 1]",
}
BETAS = ("disc_betas", "sac_betas")  # Adam's (beta1, beta2), each in [0, 1)
WIDTHS = ("actor_hidden_dims", "critic_hidden_dims")


def _inside(value: float, interval: str) -> bool:
    """Whether `value` lies in an interval written like "(0, 1]" (NaN lies in none)."""
    low, high = (float(bound) for bound in interval[1:-1].split(","))
    above = value >= low if interval[0] == "[" else value > low
    below = value <= high if interval[-1] == "]" else value < high
    return bool(above and below and not math.isinf(value))


def check_ranges(config: SD2AILConfig) -> None:
    """One ConfigError naming the first numeric option outside its range (MIN_INTS, INTERVALS, BETAS, WIDTHS)."""
    for name, low in MIN_INTS.items():
        value = getattr(config, name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
            unset = " (or unset)" if name in ("eta_anneal_steps", "torch_threads") else ""
            raise ConfigError(f"{name} must be an integer >= {low}{unset}, got {value}")
    if config.time_embed_dim % 2:
        raise ConfigError(f"time_embed_dim must be even (sin and cos halves), got {config.time_embed_dim}")
    for name, interval in INTERVALS.items():
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not _inside(value, interval):
            raise ConfigError(f"{name} must be a finite number in {interval}, got {value}")
    for name in BETAS:
        betas = tuple(getattr(config, name))
        if len(betas) != 2 or not all(_inside(b, "[0, 1)") for b in betas):
            raise ConfigError(f"{name} must be two Adam betas in [0, 1), got {list(betas)}")
    for name in WIDTHS:
        dims = list(getattr(config, name))
        if not dims or any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in dims):
            raise ConfigError(f"{name} must be a non-empty list of layer widths >= 1, got {dims}")
    if not config.beta_start < config.beta_end:
        raise ConfigError(f"need 0 < beta_start < beta_end < 1, got {config.beta_start}, {config.beta_end}")
    if not config.log_std_min < config.log_std_max:
        raise ConfigError(f"need log_std_min < log_std_max, got {config.log_std_min}, {config.log_std_max}")
    episodes = config.expert_episodes
    if episodes is not None and (not episodes or any(isinstance(e, bool) or not isinstance(e, int) or e < 0
                                                     for e in episodes)):
        raise ConfigError(f"expert_episodes must be a non-empty list of episode indices >= 0 (or unset), got "
                          f"{episodes}")
    bounds = (config.action_low, config.action_high)
    if (bounds[0] is None) != (bounds[1] is None):
        raise ConfigError("action_low and action_high are set together (they are the env's action bounds)")
    if bounds[0] is not None and (len(bounds[0]) != len(bounds[1]) or
                                  not all(lo < hi for lo, hi in zip(*bounds, strict=True))):
        raise ConfigError(f"action_low must be below action_high in every dim, got {bounds[0]} and {bounds[1]}")


@OptimizerConfig.register_subclass("sd2ail_adam")
@dataclass
class FusedAdamConfig(AdamConfig):
    """lerobot's Adam with torch's fused kernel (one pass over all params instead of a per-tensor loop)."""

    def build(self, params: OptimizerParams) -> torch.optim.Optimizer:
        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        return torch.optim.Adam(params, fused=True, **kwargs)


@PreTrainedConfig.register_subclass("sd2ail")
@dataclass
class SD2AILConfig(PreTrainedConfig):
    """Configuration of the SD2AIL policy (SAC learner + diffusion discriminator + pseudo-experts + PEDR)."""

    # --- variants (one switch each; the paper's rows and ablations) ---
    reward_source: str = "discriminator"  # "discriminator": r = -log(1 - D(s,a)); "env": plain SAC (trains experts)
    discriminator_type: str = "diffusion"  # "diffusion": D = mean_t exp(-L_diff) (DiffAIL/SD2AIL); "mlp": GAIL-style
    use_pseudo_experts: bool = True  # synthesise pseudo-experts by reverse diffusion and train D on them
    use_pedr: bool = True  # prioritized expert demonstration replay; False: uniform sampling, unit weights
    behavior_cloning: bool = False  # BC row: the actor minimises bc_loss on the experts; no env, no D, no Q

    # every training tensor (buffers, sum trees, RNG streams, networks) lives here; "cpu" unless asked (not lerobot's
    # auto-selected GPU): "cuda" trains on a GPU
    device: str | None = "cpu"
    # LeRobot's default is True, which makes every lerobot-train command without --policy.repo_id fail; here None
    # means "push when a repo id is given", and an explicit true/false is kept
    push_to_hub: bool | None = None  # type: ignore[assignment]

    # --- task and data (resolved from lerobot-train's --env / --dataset when left unset) ---
    env_task: str | None = None  # Gymnasium id the policy collects from (default: --env.task, then the dataset's task)
    env_task_kwargs: dict[str, bool | int | float | str] = field(default_factory=dict)  # passed to gym.make
    expert_episodes: list[int] | None = None  # real expert trajectories (default: --dataset.episodes, then all)
    ignore_terminations: bool = False  # True: the reference's no_terminal (bootstrap through falls); task presets
    fallen_tail_steps: int | None = None  # with ignore_terminations: end an episode K steps after its first
    # termination, stored as a truncation (bootstrapped), so the replay holds far fewer fallen frames (deviation)
    # behaviour-cloning term on the actor (deviation): loss_pi + lambda * L_BC on a batch of real expert frames,
    # lambda going linearly from bc_weight to 0 over bc_anneal_steps updates (0: off, the paper). bc_loss: "nll" =
    # -log pi(a_E|s_E) (also sharpens sigma, against the temperature's entropy target); "mse" = ||tanh(mu(s_E)) -
    # a_E||^2 summed over action dims (the mean action only). The behavior_cloning row trains on bc_loss alone
    bc_weight: float = 0.0
    bc_anneal_steps: int = 50_000
    bc_loss: str = "nll"
    action_low: list[float] | None = None  # env action bounds (filled from the env's action space)
    action_high: list[float] | None = None
    obs_std_floor: float = 1e-2  # lower bound on the expert std used to normalise observations
    normalize_observations: bool = True  # False: identity normaliser (obs_mean 0, obs_std 1); expert script uses it
    obs_clip: float = 0.0  # > 0: clip each normalised observation dim (and pseudo-experts' state dims) to +-obs_clip

    # --- diffusion model over x = (s, a) (paper Sec. 3; reference MLP noise predictor) ---
    diffusion_steps: int = 10  # T
    beta_start: float = 1e-4  # beta_1 of the linear schedule
    beta_end: float = 2e-2  # beta_T
    disc_hidden_dim: int = 256  # width of the noise predictor eps_phi (reference: 256 Hopper, 128 others)
    disc_num_layers: int = 3  # hidden Linear+Mish blocks of eps_phi (the mlp discriminator has 2 tanh layers)
    time_embed_dim: int = 16  # sinusoidal embedding of t
    disc_inference_precision: str = "auto"  # no-grad D passes (reward, filter, sampling): auto|bfloat16|float32
    disc_lr: float = 3e-5  # Adam lr of the discriminator (reference)
    disc_betas: tuple[float, float] = (0.9, 0.999)
    gradient_penalty_weight: float = 0.0  # lambda_GP (reference: 0 Hopper, 1e-3 Walker2d, 0.1 HalfCheetah/Ant)
    reward_eps: float = 1e-6  # D clamped into [eps, 1 - eps] so r = -log(1 - D) stays finite
    reward_scale: float = 2.0  # SAC reward scale applied to the surrogate reward (reference)
    reward_form: str = "softplus"  # "softplus": r = -log(1 - D) (paper); "logit": r = log D - log(1 - D) (deviation)

    # --- pseudo-expert synthesis (paper Sec. 3.2) ---
    num_generated_per_update: int = 256  # reverse-diffused samples per update, kept only if D > tau
    synthesis_start: str = "noise"  # x_T of the reverse chain: "noise" = N(0, I) (paper); "experts" = real expert
    # frames of the batch noised to step T, the distribution the forward process ends in (deviation)
    # tau logged (and in sd2ail_summary.json) before the first synthesis; each synthesis takes tau = mean D of its
    # update's real-expert batch
    tau_init: float = 1.0
    pseudo_buffer_capacity: int = 100_000  # pooled FIFO pseudo-expert buffer
    pseudo_to_real_ratio: int = 7  # pseudo : real experts per discriminator batch (7k : k)
    pseudo_seed_dataset: str | None = None  # pseudo-expert dataset (folder or Hub id) pre-filling the buffer
    pseudo_export: bool = False  # write the pseudo-expert buffer as a LeRobotDataset in each checkpoint/pseudo_experts
    pseudo_export_repo_id: str | None = None  # at the end of training (push_to_hub): push the final buffer to this id

    # --- PEDR (paper Sec. 3.3) ---
    expert_batch_size: int = 256  # real experts per discriminator batch, split evenly over trajectories (reference
    # code: 256 // n_traj from each; the paper's text says k = 64); pseudo-experts: pseudo_to_real_ratio x this
    zeta: float = 0.7  # P(i) = p_i^zeta / sum_k p_k^zeta (the reference's exp_specs: 0.8, Ant 0.6)
    eta_start: float = 0.4  # w_i = (N P(i))^-eta / max_j w_j, eta annealed linearly ...
    eta_end: float = 1.0  # ... to eta_end at eta_anneal_steps updates
    # default: lerobot-train --steps, which count the warm-up too: a run ends just short of eta_end (0.98 at 150k)
    eta_anneal_steps: int | None = None
    priority_eps: float = 0.01  # p_i = min(|1 - D_i| + eps, 1)

    # --- SAC learner ---
    actor_hidden_dims: list[int] = field(default_factory=lambda: [256, 256])
    critic_hidden_dims: list[int] = field(default_factory=lambda: [256, 256])
    critic_layer_norm: bool = False  # LayerNorm before each hidden ReLU of the critics (deviation; RLPD's critic)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    temperature_lr: float = 3e-4  # 0: alpha stays at init_temperature (no tuning)
    sac_betas: tuple[float, float] = (0.25, 0.999)  # reference code; plain-SAC expert presets use (0.9, 0.999)
    discount: float = 0.99  # gamma
    polyak_tau: float = 0.005  # target networks: theta' <- tau theta + (1 - tau) theta'
    # > 0 (a deviation): an average of the actor's weights, theta_bar <- tau theta + (1 - tau) theta_bar after every
    # update, acts in evaluation (deterministic actions); the online actor still collects and is what SAC trains
    actor_ema_tau: float = 0.0
    eval_actor: str = "ema"  # with actor_ema_tau > 0: "ema" or "online" (evaluate the trained actor of the checkpoint)
    init_temperature: float = 0.2  # alpha_0, tuned automatically unless temperature_lr = 0
    target_entropy_scale: float = 0.5  # target entropy = -scale * |A| (reference: -|A|/2 on its log-density, which
    # is (|A| - 1) * log(2 pi) / 2 too high; docs/deviations.md gives the scale that matches it)
    entropy_backup: bool = True  # False: the critic target drops -alpha log pi(a'|s') (deviation; the actor keeps it)
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    actor_mean_reg: float = 1e-3  # + w E[mu(s)^2] on the pre-tanh mean (reference: rlkit SAC's policy_mean_reg_weight)
    actor_log_std_reg: float = 1e-3  # + w E[log sigma(s)^2] (reference: policy_std_reg_weight)
    agent_batch_size: int = 256
    replay_capacity: int = 1_000_000
    warmup_steps: int = 5000  # uniformly random env steps before the first update
    env_steps_per_update: int = 1  # inverse update-to-data ratio
    disc_updates_every: int = 1  # discriminator (and synthesis) every N updates

    # --- runtime ---
    torch_threads: int | None = 1  # torch.set_num_threads for the training process (this RL is update-bound)
    # process-wide settings applied when training starts (lerobot_sd2ail/process.py): keep freed activations in
    # glibc's heap (no-op off glibc), and turn SIGINT/SIGTERM into a checkpoint written before the process exits
    tune_allocator: bool = True
    checkpoint_on_signal: bool = True
    # torch.compile the diffusion passes (confidence, training confidence, reverse sampling): true | false | None =
    # only in runs of at least COMPILE_MIN_STEPS --steps, where the ~1 min of compilation pays for itself. Falls
    # back to eager passes where torch.compile does not work; float results differ from eager in the last bits
    compile_model: bool | None = None
    # float32 linear layers on the CPU (forward and backward, every network): "aten" = torch's default BLAS (MKL on
    # x86); "onednn" = oneDNN's kernels, faster where MKL takes its AVX2 path on a CPU with AVX-512 (AMD EPYC); the
    # same products, float results differ in the last bits (lerobot_sd2ail/cpu_linear.py, README's Performance)
    cpu_float32_linear: str = "aten"

    # --- logging ---
    log_freq: int = 1000  # console/wandb log of SD2AIL metrics every N lerobot-train steps with an update (0: never)

    # IDENTITY only: the observation normalisation and the action map live in the model (normalize_observations)
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        self._push_follows_repo_id = self.push_to_hub is None  # not a field: config.json saves it unset again
        if self.push_to_hub is None:
            self.push_to_hub = self.repo_id is not None
        if self.reward_source not in REWARD_SOURCES:
            raise ConfigError(f"reward_source must be one of {REWARD_SOURCES}, got '{self.reward_source}'")
        if self.discriminator_type not in DISCRIMINATOR_TYPES:
            kind = self.discriminator_type
            raise ConfigError(f"discriminator_type must be one of {DISCRIMINATOR_TYPES}, got '{kind}'")
        if self.synthesis_start not in SYNTHESIS_STARTS:
            raise ConfigError(f"synthesis_start must be one of {SYNTHESIS_STARTS}, got '{self.synthesis_start}'")
        if self.bc_loss not in BC_LOSSES:
            raise ConfigError(f"bc_loss must be one of {BC_LOSSES}, got '{self.bc_loss}'")
        if self.reward_form not in REWARD_FORMS:
            raise ConfigError(f"reward_form must be one of {REWARD_FORMS}, got '{self.reward_form}'")
        if self.fallen_tail_steps is not None and (self.fallen_tail_steps < 0 or not self.ignore_terminations):
            raise ConfigError(f"fallen_tail_steps must be >= 0 and needs ignore_terminations=true, got "
                              f"{self.fallen_tail_steps}")
        if problem := make_option_in(self.env_task_kwargs, "lerobot-train's --env.episode_length sets it"):
            raise ConfigError(f"env_task_kwargs={self.env_task_kwargs}: {problem}")
        if self.eval_actor not in EVAL_ACTORS:
            raise ConfigError(f"eval_actor must be one of {EVAL_ACTORS}, got '{self.eval_actor}'")
        if self.disc_inference_precision not in INFERENCE_PRECISIONS:
            raise ConfigError(
                f"disc_inference_precision must be one of {INFERENCE_PRECISIONS}, got '{self.disc_inference_precision}'"
            )
        if self.cpu_float32_linear not in LINEAR_BACKENDS:
            raise ConfigError(f"cpu_float32_linear must be one of {LINEAR_BACKENDS}, got '{self.cpu_float32_linear}'")
        normalised = sorted(k for k, mode in self.normalization_mapping.items() if mode != NormalizationMode.IDENTITY)
        if normalised:
            mode = self.normalization_mapping[normalised[0]]
            raise ConfigError(f"normalization_mapping must be IDENTITY for every feature type, got {normalised[0]}="
                              f"{getattr(mode, 'value', mode)}: SD2AIL normalises observations and maps actions "
                              "inside the model (see normalize_observations)")
        check_ranges(self)
        if self.actor_ema_tau > 0 and self.behavior_cloning:
            raise ConfigError("actor_ema_tau averages the SAC actor over its updates: the BC row (behavior_cloning) "
                              "has none of them")
        pseudo_io = {"pseudo_seed_dataset": self.pseudo_seed_dataset, "pseudo_export": self.pseudo_export,
                     "pseudo_export_repo_id": self.pseudo_export_repo_id}
        if any(pseudo_io.values()) and not self.uses_pseudo_experts:
            used = ", ".join(name for name, value in pseudo_io.items() if value)
            raise ConfigError(f"{used} needs pseudo-experts (a diffusion discriminator with use_pseudo_experts=true)")
        for name in ("repo_id", "pseudo_export_repo_id"):  # checked here: lerobot-train pushes only after training
            if getattr(self, name) is not None:
                try:
                    validate_repo_id(getattr(self, name))
                except HFValidationError as e:
                    raise ConfigError(f"{name}: {e}") from None
        if self.pseudo_export_repo_id and not self.push_to_hub:
            raise ConfigError(
                "pseudo_export_repo_id is pushed with the model at the end of training: needs push_to_hub"
            )

    @property
    def uses_discriminator(self) -> bool:
        """Whether a discriminator is trained (every variant but plain SAC and BC)."""
        return self.reward_source == "discriminator" and not self.behavior_cloning

    def compiles(self, steps: int) -> bool:
        """Whether a run of `steps` lerobot-train steps compiles the diffusion passes (compile_model, else its default:
        runs of at least COMPILE_MIN_STEPS)."""
        return self.compile_model if self.compile_model is not None else steps >= COMPILE_MIN_STEPS

    @property
    def uses_pseudo_experts(self) -> bool:
        """Pseudo-experts need a diffusion model to sample from."""
        return self.uses_discriminator and self.use_pseudo_experts and self.discriminator_type == "diffusion"

    @property
    def variant(self) -> str:
        """The paper row this configuration implements."""
        if self.behavior_cloning:
            return "BC"
        if self.reward_source == "env":
            return "SAC (env reward)"
        if self.discriminator_type == "mlp":
            return "GAIL (MLP discriminator)"
        names = {(True, True): "SD2AIL", (False, False): "DiffAIL", (True, False): "pseudo-only",
                 (False, True): "PEDR-only"}
        return names[(self.use_pseudo_experts, self.use_pedr)]

    @property
    def pseudo_batch_size(self) -> int:
        return self.pseudo_to_real_ratio * self.expert_batch_size

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def _save_pretrained(self, save_directory: Path) -> None:
        """config.json; a push_to_hub that followed repo_id is saved unset, so that a --policy.repo_id given when
        fine-tuning from the checkpoint pushes, as on a fresh run."""
        if not getattr(self, "_push_follows_repo_id", False):
            return super()._save_pretrained(save_directory)
        resolved, self.push_to_hub = self.push_to_hub, None
        try:
            super()._save_pretrained(save_directory)
        finally:
            self.push_to_hub = resolved

    def get_optimizer_preset(self) -> FusedAdamConfig:
        """One Adam; each part (discriminator, critic, actor, temperature) is a param group with its own lr/betas.

        lerobot-train asks for the preset right after parsing, before it loads the dataset (not on --resume): the
        dataset selection (--dataset.root, --dataset.episodes) is checked here, so its errors come first and clear.
        """
        check_dataset_selection(internals.train_pipeline_config())
        return FusedAdamConfig(lr=self.critic_lr, betas=self.sac_betas, weight_decay=0.0, grad_clip_norm=0.0)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if OBS_STATE not in self.input_features:
            images = [k for k, ft in self.input_features.items() if ft.type is FeatureType.VISUAL]
            found = f"image-only features {images}" if images else f"features {sorted(self.input_features)}"
            raise ConfigError(f"sd2ail needs a state observation '{OBS_STATE}' in the dataset; it has {found}")
        if ACTION not in self.output_features:
            found = sorted(self.output_features)
            raise ConfigError(f"sd2ail needs an '{ACTION}' feature in the dataset; it has {found}")
        if len(self.input_features[OBS_STATE].shape) != 1 or len(self.output_features[ACTION].shape) != 1:
            raise ConfigError(
                f"sd2ail needs 1-D '{OBS_STATE}' and '{ACTION}', got shapes "
                f"{self.input_features[OBS_STATE].shape} and {self.output_features[ACTION].shape}"
            )

    @property
    def obs_dim(self) -> int:
        return int(self.input_features[OBS_STATE].shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.output_features[ACTION].shape[0])
