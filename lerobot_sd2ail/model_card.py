"""The model card of a pushed or bundled SD2AIL checkpoint: hub_cards/model_card.md filled with the run's values."""

from __future__ import annotations

from importlib.resources import files
from typing import TYPE_CHECKING, Any

from huggingface_hub import ModelCard, ModelCardData

from lerobot_sd2ail import internals, synthetic
from lerobot_sd2ail.checkpoint_extras import checkpoint_summary

if TYPE_CHECKING:
    from lerobot_sd2ail.protocols import TrainedPolicy


def _deterministic_actions(policy: TrainedPolicy) -> str:
    """What acts in evaluation: tanh(mean) of the online actor, or of its weight average."""
    cfg = policy.config
    if cfg.actor_ema_tau > 0 and cfg.eval_actor == "ema":
        return f"deterministic tanh(mean) actions of the actor's weight average (actor_ema_tau={cfg.actor_ema_tau:g})"
    return "deterministic tanh(mean) actions"


def _evaluation_text(policy: TrainedPolicy) -> str:
    ctx = policy.train_context
    info = internals.train_loop_eval_info()
    actions = _deterministic_actions(policy)
    if info is None or ctx is None or not ctx.train_cfg.eval_freq or not info.get("per_task"):
        return (f"Not evaluated during training. Evaluate with the `lerobot-eval` command below ({actions}; "
                "lerobot-eval seeds episode i with `--seed` + i).")
    cfg = ctx.train_cfg
    returns = [r for task in info.get("per_task", []) for r in task["metrics"]["sum_rewards"]]
    step = cfg.steps // cfg.eval_freq * cfg.eval_freq
    seed = "unseeded" if cfg.seed is None else f"episode i reset with seed {cfg.seed} + i"
    length = getattr(cfg.env, "episode_length", None)
    limit = "its own time limit" if length is None else f"episodes of at most {length} steps (--env.episode_length)"
    return (f"Average return **{sum(returns) / len(returns):.2f}** over {synthetic.plural(len(returns), 'episode')} "
            f"(per episode: {', '.join(f'{r:.1f}' for r in returns)}). Protocol: lerobot-train's evaluation at step "
            f"{step} on `{cfg.env.task}` with {limit}, {actions}, {seed}.")


def render_model_card(policy: TrainedPolicy, dataset_repo_id: str | None, license: str | None,
                      tags: list[str] | None, *, summary: dict[str, Any] | None = None, evaluation: str | None = None,
                      repo_id: str | None = None) -> ModelCard:
    """The model card of hub_cards/model_card.md with the run's real values (lerobot's generate_model_card hook).

    For a checkpoint loaded back, `summary` (its sd2ail_summary.json), `evaluation` (text of an evaluation made
    after training) and `repo_id` (where it is used from) stand in for the live run's."""
    cfg = policy.config
    summary = summary or checkpoint_summary(policy)
    repo_id = repo_id or cfg.repo_id
    expert, ctx = summary.get("expert"), policy.train_context
    steps = "unknown (not saved by lerobot-train)"
    if "step" in summary:
        total = f" of {ctx.steps}" if ctx is not None else ""
        steps = f"{summary['step']}{total} lerobot-train steps: "
        steps += (f"{summary['updates']} behaviour-cloning updates on the expert frames (no env steps)"
                  if cfg.behavior_cloning else f"{summary['env_steps']} env steps, {summary['updates']} SD2AIL "
                  f"updates after {cfg.warmup_steps} random warm-up steps")
    pseudo = "not used by this variant"
    if cfg.uses_pseudo_experts and "pseudo_buffer" in summary:
        pseudo = f"{summary['pseudo_buffer']} samples (capacity {cfg.pseudo_buffer_capacity})"
        if cfg.pseudo_export_repo_id:
            pseudo += f", published as the dataset `{cfg.pseudo_export_repo_id}`"
    card_data = ModelCardData(
        license=license or "apache-2.0", library_name="lerobot", pipeline_tag="robotics", model_name="sd2ail",
        tags=sorted(set(tags or []) | {"robotics", "lerobot", "sd2ail", "imitation-learning", str(cfg.env_task)}),
        datasets=[dataset_repo_id] if dataset_repo_id else None,
    )
    template = files("lerobot_sd2ail").joinpath("hub_cards", "model_card.md").read_text(encoding="utf-8")
    return ModelCard.from_template(
        card_data, template_str=template, repo_id=repo_id, task=cfg.env_task, variant=cfg.variant,
        task_kwargs=f" with `{cfg.env_task_kwargs}`" if cfg.env_task_kwargs else "",
        dataset_repo_id=dataset_repo_id,
        expert=(f"{expert['trajectories']} trajector{'y' if expert['trajectories'] == 1 else 'ies'} "
                f"({expert['frames']} frames; episodes {expert['episodes'] or 'all'})") if expert else "unknown",
        steps=steps, pseudo=pseudo, evaluation=evaluation or _evaluation_text(policy),
        synthesize=_synthesize_command(cfg, repo_id, dataset_repo_id, expert),
        tau=f"{summary['tau']:.6g} over {summary['tau_frames']} frames" if "tau" in summary else "not used",
        switches=[(name, str(value).lower() if isinstance(value, bool) else value)
                  for name, value in summary["switches"].items()],
    )


def _synthesize_command(cfg: Any, repo_id: str | None, dataset_repo_id: str | None, expert: dict | None) -> str:
    """The card's `lerobot-sd2ail synthesize` line (after a newline), or "" for a variant without pseudo-experts; a
    checkpoint whose chains start from noised expert frames also names the expert dataset they need."""
    if not cfg.uses_pseudo_experts:
        return ""
    line = f"\nlerobot-sd2ail synthesize --policy.path={repo_id} --num-samples 100000 --repo-id <user>/<dataset>"
    if cfg.synthesis_start != "experts":
        return line
    episodes = " ".join(map(str, expert["episodes"])) if expert and expert["episodes"] else ""
    return (line + f" \\\n  --expert-dataset <local folder of {dataset_repo_id or 'the expert dataset'}>"
            + (f" --expert-episodes {episodes}" if episodes else ""))
