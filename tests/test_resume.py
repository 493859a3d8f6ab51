"""Exact resume: a resumed lerobot-train run against an uninterrupted one (weights, buffers, counters, env state),
a SIGTERM's checkpoint, which checkpoint `last` names, and the signal handlers given back."""

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from test_train import BIN, ENV, TINY, data_args, train

from lerobot_sd2ail.synthetic import PseudoExperts, write_pseudo_expert_dataset


def assert_same_run_state(a: Path, b: Path, atol: float = 0.0) -> None:
    """Two checkpoints (checkpoints/<step> folders) hold the same weights, buffers and counters: byte for byte, or
    with floats within `atol` (where float summation order may differ, as on a GPU)."""
    for part in ("pretrained_model/model.safetensors", "sd2ail_state/buffers.safetensors"):
        ta, tb = (load_file(str(root / part)) for root in (a, b))
        assert ta.keys() == tb.keys(), part
        differ = [k for k in ta if not (torch.equal(ta[k], tb[k]) or (
            atol > 0 and ta[k].is_floating_point() and torch.allclose(ta[k], tb[k], rtol=0.0, atol=atol)))]
        assert not differ, f"{part}: {differ}"
    sa, sb = (json.loads((root / "sd2ail_state" / "state.json").read_text()) for root in (a, b))
    floats = [k for k, v in sa.items() if isinstance(v, float)]
    assert {k: v for k, v in sa.items() if k not in floats} == {k: v for k, v in sb.items() if k not in floats}
    assert [sa[k] for k in floats] == pytest.approx([sb.get(k) for k in floats], rel=0.0, abs=atol)


@pytest.mark.slow
def test_resume_is_exact(hopper_demos, tmp_path: Path):
    """A run resumed from its checkpoint at n of 2n steps == the uninterrupted run (weights, actor average, buffers,
    RNG streams), with eta's horizon following --steps (the default); extending a run to other --steps warns that it
    does not, and a learning rate changed on the command line takes over from the checkpoint's (lerobot-train puts the
    saved one back). The actor average changes nothing else of a run: without it, the same weights and buffers."""
    defaults = [a for a in TINY if not a.startswith("--policy.eta_anneal_steps=")]
    common = [*defaults, *data_args(hopper_demos, "[0,2]"), "--save_freq=60", "--policy.actor_ema_tau=0.05"]
    straight, resumed, extended = tmp_path / "straight", tmp_path / "resumed", tmp_path / "extended"
    train([*common, "--steps=120", f"--output_dir={straight}"])
    without = tmp_path / "without_average"
    train([*common[:-1], "--steps=120", "--save_freq=120", f"--output_dir={without}"])
    a, b = (load_file(str(root / "checkpoints/000120/pretrained_model/model.safetensors"))
            for root in (straight, without))
    average = {k for k in a if k.startswith("sac.actor_ema.")}
    assert average and a.keys() - b.keys() == average
    assert all(torch.equal(b[k], a[k]) for k in b)
    for part in ("buffers.safetensors", "state.json"):
        assert (straight / "checkpoints/000120/sd2ail_state" / part).read_bytes() == (
            without / "checkpoints/000120/sd2ail_state" / part).read_bytes(), part
    shutil.copytree(straight / "checkpoints" / "000060", resumed / "checkpoints" / "000060")  # stopped there
    config = resumed / "checkpoints" / "000060" / "pretrained_model" / "train_config.json"
    log = train([f"--config_path={config}", "--resume=true", f"--output_dir={resumed}"])
    assert "not the checkpoint's" not in log.stdout + log.stderr
    assert_same_run_state(straight / "checkpoints/000120", resumed / "checkpoints/000120")
    assert json.loads((resumed / "checkpoints/000120/sd2ail_state/state.json").read_text())["env.steps"] == 120
    train([*common, "--steps=60", f"--output_dir={extended}"])
    config = extended / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    log = train([f"--config_path={config}", "--resume=true", "--steps=120", "--policy.actor_lr=0.002"])
    assert ("resuming with --steps=120, not the checkpoint's 60: eta's anneal horizon follows --steps from here"
            in log.stdout + log.stderr)
    assert "resuming with --policy.actor_lr=0.002, not the checkpoint's 0.0003" in log.stdout + log.stderr
    groups = json.loads((extended / "checkpoints/000120/training_state/optimizer_param_groups.json").read_text())
    assert [g["lr"] for g in groups] == [3e-5, 3e-4, 0.002, 3e-4]  # discriminator, critic, actor, temperature


@pytest.mark.slow
def test_a_seeded_run_resumes_without_reading_its_seed_dataset_again(hopper_demos, tmp_path: Path):
    """The pseudo buffer, seed samples included, comes back from the checkpoint: the seed may be gone by then."""
    rng = np.random.default_rng(0)
    seed = write_pseudo_expert_dataset(
        PseudoExperts(rng.normal(size=(40, 11)).astype(np.float32), rng.uniform(-1, 1, (40, 3)).astype(np.float32),
                      np.full(40, 0.9, np.float32), np.zeros(40, np.int64)),
        "local/seed", tmp_path / "seed", "Hopper-v5", {}, {"generated_by": "a test", "source": "random numbers"})
    run = tmp_path / "run"
    first = train([*TINY, *data_args(hopper_demos), "--steps=60", "--save_freq=60", f"--output_dir={run}",
                   f"--policy.pseudo_seed_dataset={seed}"])
    assert "seeded 40 pseudo-experts" in first.stdout + first.stderr
    shutil.rmtree(seed)
    resumed = train([f"--config_path={run / 'checkpoints/last/pretrained_model/train_config.json'}", "--resume=true",
                     "--steps=80"])
    assert f"pseudo_seed_dataset={seed} is not read" in resumed.stdout + resumed.stderr
    scalars = json.loads((run / "checkpoints" / "000080" / "sd2ail_state" / "state.json").read_text())
    assert scalars["env.steps"] == 80
    at_60, at_80 = (load_file(str(run / "checkpoints" / step / "sd2ail_state" / "buffers.safetensors"))["pseudo.data"]
                    for step in ("000060", "000080"))
    assert at_60.shape[0] >= 40 and torch.equal(at_80[: at_60.shape[0]], at_60)  # seed samples first, then generated


@pytest.mark.parametrize("text, complete", [('{"step": 5}', True), ('{"step": 4}', False), ("{}", False),
                                            ("[5]", False), ("{not json", False), (None, False)])
def test_a_checkpoint_is_complete_only_with_a_readable_step_that_last_names(tmp_path: Path, text, complete):
    """What the signal handler relies on before keeping a checkpoint instead of rewriting it."""
    from lerobot_sd2ail.signals import is_complete_checkpoint

    checkpoint = tmp_path / "checkpoints" / "000005"
    (checkpoint / "training_state").mkdir(parents=True)
    if text is not None:
        (checkpoint / "training_state" / "training_step.json").write_text(text)
    (tmp_path / "checkpoints" / "last").symlink_to("000005")
    assert is_complete_checkpoint(checkpoint, 5) is complete


def test_after_the_last_update_a_first_signal_lets_the_run_finish_and_a_second_stops_it():
    """lerobot-train's final save, eval and Hub push come after the last update: a first Ctrl-C / SIGTERM there lets
    them finish (the final evaluation would otherwise be lost for good), then the handlers are given back."""
    from types import SimpleNamespace

    from lerobot_sd2ail.context import TrainContext
    from lerobot_sd2ail.signals import SignalCheckpointer

    def mine(signum, frame) -> None:
        raise AssertionError("not called")

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for sig in handlers:
            signal.signal(sig, mine)
        context = TrainContext(10, 0, None, "mujoco", "Hopper-v5", {}, None, 1, 0, SimpleNamespace())
        checkpointer = SignalCheckpointer(context)
        assert all(signal.getsignal(sig) == checkpointer._request for sig in handlers)
        checkpointer.release()
        assert all(signal.getsignal(sig) == checkpointer._finishing for sig in handlers)
        signal.raise_signal(signal.SIGTERM)  # the first: noted, the run goes on
        assert all(signal.getsignal(sig) is mine for sig in handlers)
        with pytest.raises(AssertionError, match="not called"):  # the second reaches the handler found at start
            signal.raise_signal(signal.SIGINT)
        again = SignalCheckpointer(context)  # a signal during the last update: finishing, handlers given back
        again._request(signal.SIGINT, None)
        again.release()
        assert all(signal.getsignal(sig) is mine for sig in handlers)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


@pytest.mark.slow
def test_sigterm_writes_a_checkpoint_then_the_run_resumes_as_if_never_stopped(hopper_demos, tmp_path: Path):
    out, log = tmp_path / "run", tmp_path / "log.txt"
    # a 100k-step run would compile its passes; this one stops early
    common = [*TINY, *data_args(hopper_demos), "--policy.compile_model=false"]
    args = [*common, "--steps=100000", "--save_freq=100000", f"--output_dir={out}"]
    with log.open("w") as sink:
        proc = subprocess.Popen([str(BIN / "lerobot-train"), *args], env=ENV, stdout=sink, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 600
        while "pseudo_buffer=" not in log.read_text():  # the policy's metrics line: updates are running
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 128 + signal.SIGTERM, log.read_text()[-3000:]
    last = (out / "checkpoints" / "last").resolve()
    step = int(last.name)
    assert 0 < step < 100000 and f"checkpoints/{last.name} before exiting" in log.read_text()
    assert (last / "training_state").is_dir() and (last / "pretrained_model" / "model.safetensors").is_file()
    assert json.loads((last / "sd2ail_state" / "state.json").read_text())["env.steps"] == step
    train([f"--config_path={last / 'pretrained_model' / 'train_config.json'}", "--resume=true", f"--steps={step + 20}"])
    assert int((out / "checkpoints" / "last").resolve().name) == step + 20
    straight = tmp_path / "straight"  # the same run without the signal: identical weights, buffers and counters
    train([*common, f"--steps={step + 20}", f"--save_freq={step + 20}", f"--output_dir={straight}"])
    assert_same_run_state(straight / "checkpoints" / "last", out / "checkpoints" / "last")
