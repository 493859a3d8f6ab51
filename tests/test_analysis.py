"""The analysis formulas (Fréchet distance, Pearson, smoothing, the paper's protocols) and the training metrics."""

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import DEMO_REPO_ID
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from lerobot_sd2ail import analysis, run_metrics
from lerobot_sd2ail.configuration_sd2ail import SD2AILConfig
from lerobot_sd2ail.modeling_sd2ail import SD2AILPolicy
from lerobot_sd2ail.run_metrics import TrainingAnalysis, spread_rows

RNG = np.random.default_rng(0)


# ------------------------------------------------------------------------------------------------ formulas
def test_frechet_distance_of_identical_gaussians_is_zero():
    a = RNG.normal(size=(5, 5))
    cov = a @ a.T + np.eye(5)
    mu = RNG.normal(size=5)
    assert analysis.frechet_distance_gaussians(mu, cov, mu, cov) == pytest.approx(0.0, abs=1e-9)
    x, y = RNG.multivariate_normal(mu, cov, 50_000), RNG.multivariate_normal(mu, cov, 50_000)
    assert 0.0 <= analysis.frechet_distance(x, y) < 0.02  # sampling error only (tr cov = 5 + |a|^2 ~ 30)


def test_frechet_distance_matches_the_closed_forms():
    mu1, mu2 = np.array([0.0, 1.0, -2.0]), np.array([1.0, -1.0, 0.5])
    v1, v2 = np.array([1.0, 4.0, 0.25]), np.array([9.0, 1.0, 0.25])
    diagonal = ((mu1 - mu2) ** 2).sum() + ((np.sqrt(v1) - np.sqrt(v2)) ** 2).sum()
    assert analysis.frechet_distance_gaussians(mu1, np.diag(v1), mu2, np.diag(v2)) == pytest.approx(diagonal)
    # 2x2, non-commuting: tr sqrt(M) = sqrt(tr M + 2 sqrt(det M)), M = S1^1/2 S2 S1^1/2
    s1, s2 = np.array([[2.0, 0.8], [0.8, 1.0]]), np.array([[1.0, -0.3], [-0.3, 3.0]])
    m1, m2 = np.array([0.5, 0.0]), np.array([0.0, 2.0])
    cross = np.sqrt(np.trace(s1 @ s2) + 2 * np.sqrt(np.linalg.det(s1) * np.linalg.det(s2)))
    closed = ((m1 - m2) ** 2).sum() + np.trace(s1) + np.trace(s2) - 2 * cross
    assert analysis.frechet_distance_gaussians(m1, s1, m2, s2) == pytest.approx(closed)
    assert analysis.frechet_distance_gaussians(m2, s2, m1, s1) == pytest.approx(closed)  # symmetric


def test_frechet_distance_of_samples_uses_their_mean_and_covariance():
    x, y = RNG.normal(size=(300, 4)), RNG.normal(2.0, 3.0, size=(200, 4))
    expected = analysis.frechet_distance_gaussians(x.mean(0), np.cov(x.T), y.mean(0), np.cov(y.T))
    assert analysis.frechet_distance(torch.from_numpy(x), y) == pytest.approx(expected)
    one_d = analysis.frechet_distance(x[:, :1], y[:, :1])  # 1-D: (mu1 - mu2)^2 + (sigma1 - sigma2)^2
    sx, sy = x[:, 0].std(ddof=1), y[:, 0].std(ddof=1)
    assert one_d == pytest.approx((x[:, 0].mean() - y[:, 0].mean()) ** 2 + (sx - sy) ** 2)
    with pytest.raises(ValueError, match="dims differ"):
        analysis.frechet_distance(x, y[:, :3])


def test_psd_sqrt_of_a_singular_matrix():
    v = RNG.normal(size=(4, 2))
    s = v @ v.T  # rank 2
    root = analysis.psd_sqrt(s)
    assert np.isfinite(root).all() and np.allclose(root @ root, s) and np.allclose(root, root.T)


def test_pearson_matches_numpy():
    x = RNG.normal(size=256)
    y = 0.7 * x + RNG.normal(size=256)
    assert analysis.pearson(x, y) == pytest.approx(np.corrcoef(x, y)[0, 1])
    assert analysis.pearson(torch.from_numpy(x).float(), -3 * x + 1) == pytest.approx(-1.0, abs=1e-6)
    assert np.isnan(analysis.pearson(x, np.ones(256)))


def test_smoothing_is_the_reference_edge_padded_four_point_window():
    # padded [1, 1, 2, 3, 4, 5, 5, 5], window means
    assert analysis.smooth([1, 2, 3, 4, 5]).tolist() == [1.75, 2.5, 3.5, 4.25, 4.75]
    assert analysis.smooth([7.0]).tolist() == [7.0]


def test_paper_and_final_protocols_by_hand():
    curves = [[0, 10, 20, 10, 0, 0, 5], [10, 20, 30, 20, 10, 0, 15]]
    # seed means [5, 15, 25, 15, 5, 0, 10] -> smoothed [12.5, 15, 15, 11.25, 6.25, 6.25, 8.75]: max 15 at index 1,
    # where the smoothed seeds are (0+10+20+10)/4 = 10 and (10+20+30+20)/4 = 20
    assert analysis.paper_protocol(curves) == pytest.approx((15.0, 5.0))
    # last 5: seed 0 -> (20+10+0+0+5)/5 = 7, seed 1 -> (30+20+10+0+15)/5 = 15
    assert analysis.final_protocol(curves) == pytest.approx((11.0, 4.0))
    assert analysis.final_protocol([[1.0, 3.0]]) == pytest.approx((2.0, 0.0))  # fewer than 5: all of them
    assert analysis.fraction(15.0, 30.0) == 0.5 and np.isnan(analysis.fraction(1.0, 0.0))


def test_the_nearest_neighbour_reference_spans_every_trajectory():
    """4 trajectories of 1000 frames, 2000 reference rows: every second frame, the last trajectory's included."""
    frames = torch.arange(4000.0)[:, None]  # row i holds i
    rows = spread_rows(frames, 2000)[:, 0].long()
    assert rows[0] == 0 and rows[-1] == 3999 and set(torch.diff(rows).tolist()) <= {1, 2, 3}
    assert torch.bincount(rows // 1000).tolist() == [500, 500, 500, 500]
    assert torch.equal(spread_rows(frames[:700], 2000), frames[:700])


# ------------------------------------------------------------------------------------------------ training metrics
def make_policy_for(demos: Path, **overrides) -> SD2AILPolicy:
    """A small in-process policy (log every 5 updates) on the recorded Hopper demos."""
    settings = {"device": "cpu", "warmup_steps": 20, "agent_batch_size": 32, "expert_batch_size": 8, "log_freq": 5,
                "num_generated_per_update": 32, "disc_hidden_dim": 32, "actor_hidden_dims": [32, 32],
                "critic_hidden_dims": [32, 32]}
    meta = LeRobotDatasetMetadata(DEMO_REPO_ID, root=demos)
    return make_policy(SD2AILConfig(**{**settings, **overrides}), ds_meta=meta)


def train(policy: SD2AILPolicy, steps: int, check=None) -> list[dict]:
    """`steps` updates as lerobot-train does them; `check(policy, metrics)` runs before each `update()`."""
    optimizer = torch.optim.Adam(policy.get_optim_params())
    logged = []
    for _ in range(steps):
        loss, metrics = policy.forward({})
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if check is not None:
            check(policy, metrics)
        logged.append(metrics)
        policy.update()
    return logged


def test_analysis_metrics_on_log_steps_only_and_against_the_buffers(hopper_demos, monkeypatch):
    def spy(name: str, fn):  # noqa: ANN001, ANN202 (records each call's arguments and result)
        def wrapped(*args):  # noqa: ANN002, ANN202
            seen[name] = (args, out := fn(*args))
            return out
        return wrapped

    def check(policy: SD2AILPolicy, metrics: dict) -> None:
        run = policy.online_run
        if run.replay.sample is not seen.setdefault("replay_spy", spy("replay", run.replay.sample)):
            run.replay.sample = seen["replay_spy"]  # the run exists from the first update: spied from the next on
        step = len(steps) + 1  # lerobot-train's step after this call, which it logs at when step % log_freq == 0
        steps.append(step)
        is_log_step = step >= 20 and step % 5 == 0  # updates from the 20th env step (the end of the 20-step warm-up)
        assert ("reward_env_corr" in metrics) == is_log_step and ("fd_random_real" in metrics) == is_log_step
        if not is_log_step or "replay" not in seen:
            return
        real = torch.cat([b.data[: b.count] for b in run.experts.buffers])
        warmup = policy.normalize_obs(run.replay.storage["obs"][:20])
        random = torch.cat([warmup, run.replay.storage["action"][:20]], -1)
        assert metrics["fd_random_real"] == pytest.approx(analysis.frechet_distance(random, real))
        reward, env_reward = seen["critic"][0][2], seen["replay"][1]["env_reward"]  # this update's agent batch
        assert metrics["reward_env_corr"] == pytest.approx(analysis.pearson(reward, env_reward), abs=1e-6)
        if step == 20:  # the first update: no synthesis yet, so no tau or admission to report
            assert "tau" not in metrics and "pseudo_admission_rate" not in metrics
        else:
            assert metrics["tau"] == run.tau_conf and metrics["pseudo_buffer"] == len(run.pseudo)
        parts = ("loss_d_expert", "loss_d_agent", "loss_d_pseudo")
        assert metrics["loss_discriminator"] == pytest.approx(sum(metrics.get(k, 0.0) for k in parts), rel=1e-6)
        if len(run.pseudo) >= 2:  # fewer than PSEUDO_SAMPLE: the whole buffer, newest first
            newest = run.pseudo.data[: len(run.pseudo)].flip(0)
            assert metrics["fd_pseudo_real"] == pytest.approx(analysis.frechet_distance(newest, real))
            nn = analysis.nearest_neighbour_ratio(newest[:64], spread_rows(real, 64))  # 64 of the 218 real frames
            assert metrics["nn_pseudo_real"] == pytest.approx(nn)
            checked.append(metrics["fd_pseudo_real"])

    checked: list[float] = []
    seen: dict = {}
    steps: list[int] = []
    monkeypatch.setattr(run_metrics, "NN_SAMPLE", 64)  # fewer than the demos' frames: the reference is a spread sample
    policy = make_policy_for(hopper_demos)
    policy.sac.critic_loss = spy("critic", policy.sac.critic_loss)
    train(policy, 40, check)
    assert len(checked) >= 3
    run, rng = policy.online_run, (torch.get_rng_state(), np.random.get_state()[1].copy())
    buffers = run.state_dict()[0]
    warmup, normalize = policy.config.warmup_steps, policy.normalize_obs
    buffers_of_run = (run.experts, run.pseudo, run.replay, run.collector.env_steps)
    TrainingAnalysis().metrics(*buffers_of_run, None, warmup, normalize)  # draws no random numbers, changes no buffer
    assert torch.equal(torch.get_rng_state(), rng[0]) and (np.random.get_state()[1] == rng[1]).all()
    assert all(torch.equal(v, run.state_dict()[0][k]) for k, v in buffers.items())
    sac = [m for m in train(make_policy_for(hopper_demos, reward_source="env"), 30) if "env_steps_per_s" in m]
    assert sac and all("fd_random_real" in m and "reward_env_corr" not in m and "fd_pseudo_real" not in m
                       for m in sac)  # plain SAC: the env reward is its reward, no correlation to report
