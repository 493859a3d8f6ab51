"""`lerobot-sd2ail bench` before its runs: the plan, what it refuses (one-line errors), atomic writes, the machine
record, the report's rows (the real runs: test_bench_runs.py)."""

import importlib.metadata
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from packaging.version import Version

from lerobot_sd2ail import analysis
from lerobot_sd2ail.atomic_files import write_atomic
from lerobot_sd2ail.bench import RESUME_CONFIG, TRAIN_DIR, Bench, BenchError, machine, plan, portable
from lerobot_sd2ail.bench_report import split_attempts, summarise
from lerobot_sd2ail.cli import build_parser, main


def test_rows_report_finished_seeds_and_show_running_ones_only_while_none_has_finished():
    def run(seed: int, status: str, returns: list[float]) -> dict:
        evals = [{"step": 10 * (i + 1), "return": r} for i, r in enumerate(returns)]
        analysis_log = [{"env_steps": e["step"], "reward_env_corr": e["return"] / 100} for e in evals]
        return {"seed": seed, "status": status, "evals": evals, "analysis": analysis_log}

    done = [run(0, "done", [0, 10, 20, 10, 0, 0, 5]), run(1, "done", [10, 20, 30, 20, 10, 0, 15])]
    running = run(2, "started", [100, 100])
    row = summarise([*done, running], expert_return=30.0)
    assert (row["seeds"], row["done"], row["reported_seeds"], row["last_step"]) == (3, 2, 2, 70)
    assert (row["paper"], row["paper_std"], row["final"], row["final_std"]) == pytest.approx((15.0, 5.0, 11.0, 4.0))
    assert row["paper_fraction"] == pytest.approx(0.5) and row["reward_env_corr"] == pytest.approx(0.11)
    interim = summarise([running, run(3, "interrupted", [50, 70, 90])], expert_return=30.0)
    assert (interim["done"], interim["reported_seeds"], interim["last_step"]) == (0, 2, 20)
    assert interim["final"] == pytest.approx((100 + 60) / 2)


# ------------------------------------------------------------------------------------------------ the harness
VARIANTS = ("sd2ail", "diffail")
TINY = ["--policy.warmup_steps=50", "--policy.agent_batch_size=32", "--policy.expert_batch_size=8",
        "--policy.num_generated_per_update=32", "--policy.disc_hidden_dim=32", "--policy.actor_hidden_dims=[32,32]",
        "--policy.critic_hidden_dims=[32,32]", "--policy.log_freq=50", "--log_freq=50", "--eval.n_episodes=2",
        "--eval.batch_size=2"]


def bench_argv(out: Path, demos: Path, steps: int = 200) -> list[str]:
    return ["bench", "--out", str(out), "--dataset", f"hopper={demos}", "--trajectories", "1", "--variants",
            *VARIANTS, "--seeds", "0", "--steps", str(steps), "--eval-freq", "100", "--save-freq", "50",
            "--jobs", "2", "--", *TINY]


def run_dir(out: Path, variant: str) -> Path:
    return out / "runs" / "hopper" / "traj1" / variant / "seed0"


def test_a_dry_run_lists_the_runs_and_a_report_without_runs_lists_none(hopper_demos, tmp_path, capsys):
    """The fast tier's bench: the plan of `bench --dry-run` (nothing started), then `--report-only` on nothing."""
    out = tmp_path / "out"
    argv = bench_argv(out, hopper_demos)
    own, train_args = argv[: argv.index("--")], argv[argv.index("--") :]
    assert main([*own, "--dry-run", *train_args]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0].split() for line in lines[:2]] == [["fresh", run_dir(Path(), v).relative_to("runs")
                                                                   .as_posix()] for v in VARIANTS]
    assert lines[2] == "2 runs: 0 done, 0 to resume, 2 to start" and not out.exists()
    diffail = shlex.split(lines[1].split(": ", 1)[1])
    assert {"--steps=200", "--eval_freq=100", "--save_freq=50", "--policy.use_pseudo_experts=false",
            "--policy.use_pedr=false", *TINY} <= set(diffail)
    assert main([*own, "--report-only", *train_args]) == 0
    results = json.loads((out / "results.json").read_text())
    assert [r["status"] for r in results["runs"]] == ["not started"] * 2 and not (out / "runs").exists()


def planned(argv: list[str], configs: Path | None = None, seeds: str = "0") -> Bench:
    """The Bench `argv` plans (optionally with presets from `configs` and other seeds), as `bench` builds it."""
    argv = [*argv]
    argv[argv.index("--seeds") + 1] = seeds
    split = argv.index("--")
    return plan(build_parser().parse_args([*argv[:split], *(["--configs", str(configs)] if configs else []),
                                           *argv[split:]]))


def started(bench: Bench, **record) -> Path:
    """run.json of the plan's first run as `bench` writes it when it starts the run."""
    run = bench.runs[0]
    folder = bench.run_dir(run)
    folder.mkdir(parents=True, exist_ok=True)
    fields = {"argv": bench.command(run), "inputs": bench.inputs(run), "status": "done", **record}
    (folder / "run.json").write_text(json.dumps(fields))
    return folder


def test_a_started_run_is_refused_after_its_preset_or_expert_returns_change(hopper_demos, tmp_path, capsys):
    configs, demos = tmp_path / "configs", tmp_path / "demos"
    configs.mkdir()
    shutil.copy(Path("configs/sd2ail_hopper.json"), configs)
    shutil.copytree(hopper_demos, demos)
    argv = bench_argv(tmp_path / "out", demos)
    bench = planned(argv, configs)
    started(bench)
    assert bench.state(bench.runs[0]) == "done"
    preset = configs / "sd2ail_hopper.json"
    original = preset.read_text()
    preset.write_text(json.dumps({**json.loads(original), "steps": 123}))
    with pytest.raises(BenchError, match=f"run.json was made with another preset than {preset}; use another --out"):
        planned(argv, configs).state(bench.runs[0])
    preset.write_text(original)
    metadata = demos / "meta" / "sd2ail.json"
    recorded = json.loads(metadata.read_text())
    recorded["episode_returns"][0] += 1.0  # the same root, recorded again
    metadata.write_text(json.dumps(recorded))
    with pytest.raises(BenchError, match=f"another expert dataset than {demos} \\(other episode returns\\)"):
        planned(argv, configs).state(bench.runs[0])
    dry_run = [*argv[:1], "--dry-run", "--configs", str(configs), *argv[1:]]
    assert main(dry_run) == 2 and "another expert dataset" in capsys.readouterr().err


def test_a_checkpoint_without_its_arguments_or_a_report_of_other_arguments_is_refused(hopper_demos, tmp_path, capsys):
    argv = bench_argv(tmp_path / "out", hopper_demos)
    bench = planned(argv)
    folder = bench.run_dir(bench.runs[0])
    (folder / TRAIN_DIR / RESUME_CONFIG).parent.mkdir(parents=True)
    (folder / TRAIN_DIR / RESUME_CONFIG).write_text("{}")
    with pytest.raises(BenchError, match="has a checkpoint in .* but .*run.json records no arguments; remove"):
        bench.state(bench.runs[0])
    command = bench.command(bench.runs[0])
    started(bench, argv=command[:-1])  # one lerobot-train argument less
    assert main([*argv[:1], "--report-only", *argv[1:]]) == 2  # the report would label it with these arguments
    err = capsys.readouterr().err
    assert f"was started with other arguments (nothing where this command has {command[-1]})" in err, err
    assert err.count("\n") == 1
    assert not (tmp_path / "out" / "results.json").exists()


def test_kept_runs_outside_the_plan_must_match_what_the_plan_runs_for_their_seed(hopper_demos, tmp_path, capsys):
    out = tmp_path / "out"
    bench = planned(bench_argv(out, hopper_demos))
    run, expert = bench.runs[0], bench.experts["hopper"]
    record = {"key": run.key, "task": run.task, "trajectories": run.trajectories, "variant": run.variant,
              "seed": run.seed, "diffusion_steps": None, "status": "done", "steps": 200, "eval_freq": 100,
              "args": portable(bench.command(run)), "inputs": bench.inputs(run), "evals": [], "analysis": []}
    out.mkdir()
    (out / "results.json").write_text(json.dumps({"runs": [record], "tasks": {"hopper": {
        "episode_returns": expert.returns, "expert_return": expert.mean_return}}}))
    assert planned(bench_argv(out, hopper_demos), seeds="1").archive.runs.keys() == {run.key}
    with pytest.raises(BenchError, match=f"run {run.key} in .* was made with .*--steps=200.*, not .*--steps=400"):
        planned(bench_argv(out, hopper_demos, steps=400), seeds="1")  # its table rows would mix both
    argv = bench_argv(out, hopper_demos, steps=400)
    assert main([*argv[:1], "--dry-run", *argv[1:]]) == 2 and "was made with" in capsys.readouterr().err


def test_an_interrupted_write_leaves_the_old_file(tmp_path):
    path = tmp_path / "results.json"
    write_atomic(path, "old")
    with pytest.raises(UnicodeEncodeError):
        write_atomic(path, "new \ud800")  # fails while writing
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_write_atomic_leaves_the_mode_a_plain_write_gives_and_no_temporary_file(tmp_path):
    (tmp_path / "plain").write_text("x")
    for text in ("first", "second"):
        write_atomic(tmp_path / "results.json", text)
    assert (tmp_path / "results.json").read_text() == "second"
    assert (tmp_path / "results.json").stat().st_mode == (tmp_path / "plain").stat().st_mode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain", "results.json"]


def test_a_run_finished_meanwhile_is_not_launched_again(hopper_demos, tmp_path):
    """Another bench on the same --out finished the run after this one planned it: launch starts nothing."""
    bench = planned(bench_argv(tmp_path / "out", hopper_demos))
    folder = started(bench)
    record = (folder / "run.json").read_text()
    assert bench.launch(bench.runs[0]) is None
    assert (folder / "run.json").read_text() == record and not (folder / "train.log").exists()


@pytest.mark.parametrize(("own", "extra"), [
    ([], ["--policy.use_pedr=false"]),
    ([], ["--policy.discriminator_type", "mlp"]),
    (["--diffusion-steps", "5"], ["--policy.diffusion_steps=20"]),
])
def test_switches_that_would_change_what_a_row_ran_are_refused(hopper_demos, tmp_path, capsys, own, extra):
    """After `--`, a field a variant (or the T axis) sets would run something else under the row's label."""
    out = tmp_path / "out"
    argv = bench_argv(out, hopper_demos)
    split = argv.index("--")
    assert main([*argv[:split], *own, *argv[split:], *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {extra[0]}: the bench's variants") and err.count("\n") == 1, err
    assert not out.exists()


def reference_machine() -> dict:
    """The machine as read from /proc/cpuinfo and the installed torch distribution, without bench.machine()."""
    cpuinfo = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    name, flags = (re.search(rf"^{key}\s*:\s*(.*)$", cpuinfo, re.MULTILINE) for key in ("model name", "flags"))
    if not (name and flags):
        pytest.skip("no x86 /proc/cpuinfo model name and flags on this CPU")
    bf16 = bool(set(flags.group(1).split()) & {"avx512_bf16", "amx_bf16", "amx_tile"})
    return {"cpu": name.group(1).strip(), "torch": Version(importlib.metadata.version("torch")).public,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "native_bf16": bf16}


@pytest.mark.parametrize(("extra", "message"), [
    (["--dry-run"], "lerobot-train would refuse the arguments: unrecognized arguments: --dry-run"),
    (["--policy.bc_weight=-1"], "lerobot-train would refuse the arguments: bc_weight must be"),
    (["--policy.diffusion_steps=ten"],
     "lerobot-train would refuse the arguments: `policy.diffusion_steps`: Couldn't parse 'ten' into an int"),
])
def test_train_arguments_lerobot_train_would_refuse_are_one_line_errors_before_any_run(
        hopper_demos, tmp_path, capsys, extra: list[str], message: str):
    """A bench option after `--`, or a bad policy value, fails once before any run starts (not once per run)."""
    out = tmp_path / "out"
    assert main([*bench_argv(out, hopper_demos), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and err.count("\n") == 1, err
    assert not out.exists()


def test_a_switch_one_rows_command_refuses_fails_before_any_row_runs(hopper_demos, tmp_path, capsys):
    """The actor average suits every row but BC's: the bc row's command is refused before the sd2ail row starts."""
    out = tmp_path / "out"
    argv = bench_argv(out, hopper_demos)
    variants = argv.index("--variants")
    argv[variants + 1 : variants + 1 + len(VARIANTS)] = ["sd2ail", "bc"]
    assert main([*argv, "--policy.actor_ema_tau=0.01"]) == 2
    err = capsys.readouterr().err
    assert err == ("error: lerobot-train would refuse the arguments: actor_ema_tau averages the SAC actor over its "
                   "updates: the BC row (behavior_cloning) has none of them\n")
    assert not out.exists()


def test_an_expert_dataset_with_corrupt_metadata_is_one_line_error(hopper_demos, tmp_path, capsys):
    demos = tmp_path / "demos"
    shutil.copytree(hopper_demos, demos)
    (demos / "meta" / "sd2ail.json").write_text('{"task": "Hopper-v5",')
    out = tmp_path / "out"
    argv = bench_argv(out, demos)
    assert main([*argv[: argv.index("--")], "--dry-run", *argv[argv.index("--") :]]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {demos}/meta/sd2ail.json is not valid JSON (Expecting") and err.count("\n") == 1
    assert not out.exists()


def test_without_matplotlib_the_bench_refuses_before_any_run(hopper_demos, tmp_path, capsys, monkeypatch):
    """The report's plots need matplotlib: without it the bench stops before starting runs, not after them."""
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ModuleNotFoundError
    out = tmp_path / "out"
    assert main(bench_argv(out, hopper_demos)) == 2
    err = capsys.readouterr().err
    assert err == "error: the bench plots need matplotlib: pip install 'lerobot_policy_sd2ail[bench]'\n"
    assert not out.exists()


def test_train_arguments_lerobot_train_accepts_pass_the_check_and_each_task_variant_and_t_is_parsed(
        hopper_demos, tmp_path, capsys, monkeypatch):
    """lerobot's own parser: plugin-discovery arguments are accepted (draccus alone would refuse them); the check
    parses one command per (task, variant, T), whatever the seeds."""
    from lerobot_sd2ail import bench as bench_module

    argv = bench_argv(tmp_path / "out", hopper_demos)
    own, train_args = argv[: argv.index("--")], argv[argv.index("--") :]
    plugin = ["--env.discover_packages_path=lerobot_sd2ail", "--eval.n_episodes=3"]
    assert main([*own, "--dry-run", *train_args, *plugin]) == 0, capsys.readouterr().err
    parsed: list[list[str]] = []
    monkeypatch.setattr(bench_module, "check_train_args", parsed.append)
    assert main([*own, "--seeds", "0", "1", "2", "--diffusion-steps", "5", "10", "--dry-run", *train_args]) == 0
    keys = [(a for a in args if a.startswith("--policy.diffusion_steps=")) for args in parsed]
    assert sorted(next(k, "") for k in keys) == ["--policy.diffusion_steps=10", "--policy.diffusion_steps=10",
                                                 "--policy.diffusion_steps=5", "--policy.diffusion_steps=5"]
    assert not (tmp_path / "out").exists()


def test_sources_read_once_leaves_lerobots_help_text_unchanged(monkeypatch):
    """The parse check reads each config class's source once: the policy config's help (which draccus builds by
    looking every field up in its class's source) is the same with and without it, and inspect.getsource is
    restored."""
    import inspect

    from draccus.argparsing import ArgumentParser

    from lerobot_sd2ail import SD2AILConfig
    from lerobot_sd2ail.train_args import sources_read_once

    original = getattr(inspect.getsource, "__wrapped__", inspect.getsource)  # xdist workers memoise it at start-up
    monkeypatch.setattr(inspect, "getsource", original)
    plain = ArgumentParser(SD2AILConfig).parser.format_help()
    with sources_read_once():
        assert inspect.getsource is not original
        fast = ArgumentParser(SD2AILConfig).parser.format_help()
        assert inspect.getsource(SD2AILConfig) == original(SD2AILConfig)
    assert inspect.getsource is original
    assert fast == plain
    assert "P(i) = p_i^zeta / sum_k p_k^zeta" in " ".join(fast.split())  # a field's help, read from its source


def test_machine_names_the_cpu_and_whether_it_has_native_bf16():
    info = machine()
    assert info | {"torch": Version(info["torch"]).public} == reference_machine()


@pytest.mark.slow  # a fresh process
def test_machine_reports_the_cpu_capability_the_process_runs_with():
    script = "import json\nfrom lerobot_sd2ail.bench import machine\nprint(json.dumps(machine()))"
    env = {**os.environ, "ATEN_CPU_CAPABILITY": "default"}  # ATen's dispatch level, as the harness process runs it
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, env=env)
    assert json.loads(out.stdout.splitlines()[-1])["cpu_capability"] == "DEFAULT"


def test_nearest_neighbour_ratio_separates_copies_from_fresh_samples():
    torch.manual_seed(0)
    reference = torch.randn(500, 4)
    copies = reference[:200] + 1e-4 * torch.randn(200, 4)
    fresh = torch.randn(200, 4)
    assert analysis.nearest_neighbour_ratio(copies, reference) < 0.01
    assert 0.7 < analysis.nearest_neighbour_ratio(fresh, reference) < 1.5


def test_a_fresh_start_after_a_killed_run_is_a_new_attempt_even_glued_to_its_progress_bar():
    """A run killed outright leaves its log inside a progress-bar line (no newline): a header that follows it on that
    line (as an older bench wrote it; the bench now starts it on a new line) still starts a new attempt."""
    first = "=== bench fresh 1: lerobot-train\nEval policy at step 50\nTraining:  68%|######8   | 102/150\r"
    second = "=== bench fresh 2: lerobot-train\nEval policy at step 50\n"
    resume = "=== bench resume 3: lerobot-train --resume=true\n"
    assert split_attempts(first + second + resume) == [first, second + resume]


def test_a_report_keeps_the_records_another_bench_on_the_same_folder_wrote_meanwhile(hopper_demos, tmp_path):
    from lerobot_sd2ail.bench_report import write_report

    out = tmp_path / "out"
    argv = bench_argv(out, hopper_demos)
    seed1 = planned(argv, seeds="1")  # planned before the other bench's report exists
    assert main([*argv[: argv.index("--")], "--report-only", *argv[argv.index("--") :]]) == 0  # seed 0's records
    write_report(seed1)
    keys = [r["key"] for r in json.loads((out / "results.json").read_text())["runs"]]
    assert sorted(keys) == sorted(run_dir(Path(), v).relative_to("runs").as_posix().replace("seed0", s)
                                  for v in VARIANTS for s in ("seed0", "seed1"))
