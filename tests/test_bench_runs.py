"""A real `lerobot-sd2ail bench` run: interrupted, resumed, skipped, its records kept, its report checked; the
harness's signal handling."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from packaging.version import Version
from safetensors.torch import load_file
from test_bench import VARIANTS, bench_argv, planned, reference_machine, run_dir

from lerobot_sd2ail import analysis
from lerobot_sd2ail.cli import main


@pytest.fixture(scope="module")
def bench(hopper_demos: Path, tmp_path_factory) -> dict:
    """A bench of 2 variants x 1 seed, SIGTERMed once both runs have checkpoint 50, then run again to the end."""
    out = tmp_path_factory.mktemp("bench") / "out"
    argv = bench_argv(out, hopper_demos)
    runs = [run_dir(out, v) for v in VARIANTS]

    def interrupt() -> None:  # the harness's own SIGTERM path: it forwards the signal to its lerobot-train runs
        deadline = time.monotonic() + 300
        while not all((r / "train/checkpoints/000050").is_dir() for r in runs) and time.monotonic() < deadline:
            time.sleep(0.1)
        os.kill(os.getpid(), signal.SIGTERM)

    thread = threading.Thread(target=interrupt, daemon=True)
    thread.start()
    first = main(argv)
    thread.join()
    interrupted = {variant: {"status": json.loads((r / "run.json").read_text())["status"],
                             "step": int((r / "train/checkpoints/last").resolve().name)}
                   for variant, r in zip(VARIANTS, runs, strict=True)}
    second = main(argv)
    return {"out": out, "argv": argv, "first": first, "second": second, "interrupted": interrupted,
            "demos": hopper_demos}


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_run_gets_sigterm_when_the_harness_dies_without_stopping_it(tmp_path: Path):
    # a parent starts a child as the harness starts lerobot-train, then is SIGKILLed (no handler of its own runs)
    ready, terminated = tmp_path / "ready", tmp_path / "terminated"
    child = (f"import pathlib, signal, time\n"
             f"signal.signal(signal.SIGTERM, lambda *_: (pathlib.Path({str(terminated)!r}).touch(), exit(0)))\n"
             f"pathlib.Path({str(ready)!r}).touch()\ntime.sleep(60)")
    parent = ("import subprocess, sys, time\nfrom lerobot_sd2ail.bench import _parent_death_hook\n"
              f"subprocess.Popen([sys.executable, '-c', {child!r}], preexec_fn=_parent_death_hook())\ntime.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", parent])
    assert _wait_for(ready, 60), "the child did not start"
    proc.kill()
    proc.wait()
    assert _wait_for(terminated, 30)


def test_a_second_signal_while_the_runs_stop_still_records_them_interrupted(hopper_demos: Path, tmp_path: Path,
                                                                             capsys):
    """Ctrl-C twice: the second one arrives while a run is still writing its checkpoint (a child that takes a second
    to exit on SIGTERM, with lerobot-train's status 128 + 15); the harness waits for it and records it as
    interrupted, and says why it waits."""
    harness = planned(bench_argv(tmp_path / "out", hopper_demos))
    run = harness.runs[0]
    harness.run_dir(run).mkdir(parents=True)
    ready = tmp_path / "ready"
    child = (f"import pathlib, signal, sys, time\n"
             f"signal.signal(signal.SIGTERM, lambda *_: (time.sleep(1.0), sys.exit(143)))\n"
             f"pathlib.Path({str(ready)!r}).touch()\ntime.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", child])
    lock = os.open(harness.run_dir(run) / "lock", os.O_RDWR | os.O_CREAT)
    assert _wait_for(ready, 60), "the child did not start"
    before = signal.getsignal(signal.SIGINT)  # Python's default_int_handler; ignored in an xdist worker
    threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start()
    harness.stop({run: (proc, lock)})  # no KeyboardInterrupt out of it
    assert proc.returncode == 143
    assert json.loads((harness.run_dir(run) / "run.json").read_text())["status"] == "interrupted"
    assert "stopping: waiting for 1 run(s) to write their checkpoints" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGINT) is before


def _wait_for(path: Path, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    return path.exists()


def test_interrupted_runs_are_checkpointed_then_resumed(bench: dict):
    assert bench["first"] == 130 and bench["second"] == 0
    for variant, state in bench["interrupted"].items():
        assert state["status"] == "interrupted" and 50 <= state["step"] < 200, (variant, state)
        log = (run_dir(bench["out"], variant) / "train.log").read_text()
        assert log.count("=== bench fresh") == 1 and log.count("=== bench resume") == 1
        assert "before exiting" in log and "resumed buffers and env state" in log
        assert int((run_dir(bench["out"], variant) / "train/checkpoints/last").resolve().name) == 200
    results = json.loads((bench["out"] / "results.json").read_text())
    # paths relative to the working directory (the dataset) and to --out (the logs), never absolute ones
    assert results["tasks"]["hopper"]["dataset"] == os.path.relpath(bench["demos"], Path.cwd())
    for run in results["runs"]:  # both evaluations, whichever attempt ran them
        assert run["status"] == "done" and [e["step"] for e in run["evals"]] == [100, 200]
        assert run["log"] == f"runs/{run['key']}/train.log"
        headers = re.findall(r"^=== bench (\w+) (.+?): ", (bench["out"] / run["log"]).read_text(), re.MULTILINE)
        assert [state for state, _ in headers] == ["fresh", "resume"]
        assert [(launch["state"], launch["date"]) for launch in run["launches"]] == [(s, at[:10]) for s, at in headers]
        assert all(launch["machine"] | {"torch": Version(launch["machine"]["torch"]).public} == reference_machine()
                   for launch in run["launches"])
        assert run["missing_evals"] == [] and all(e["n_episodes"] == 2 for e in run["evals"])
        assert all(e["return"] == pytest.approx(np.mean(e["episode_returns"])) for e in run["evals"])


@pytest.mark.slow
def test_finished_runs_are_skipped(bench: dict, capsys):
    logs = {v: (run_dir(bench["out"], v) / "train.log").read_text() for v in VARIANTS}
    results = (bench["out"] / "results.json").read_text()
    assert main(bench["argv"]) == 0
    assert {v: (run_dir(bench["out"], v) / "train.log").read_text() for v in VARIANTS} == logs  # nothing ran
    assert (bench["out"] / "results.json").read_text() == results
    assert main([*bench["argv"][:1], "--dry-run", *bench["argv"][1:]]) == 0
    assert "2 runs: 2 done, 0 to resume, 0 to start" in capsys.readouterr().out


@pytest.mark.slow
def test_results_json_keeps_runs_whose_folders_are_gone(bench: dict, tmp_path: Path, capsys):
    out = tmp_path / "out"  # the report alone, as a clone of the repository has it (runs/ is not kept)
    out.mkdir()
    results = (bench["out"] / "results.json").read_text()
    (out / "results.json").write_text(results)
    argv = bench_argv(out, bench["demos"])

    def dry_run(report: dict | None = None) -> str:
        if report is not None:
            (out / "results.json").write_text(json.dumps(report))
        assert main([*argv[:1], "--dry-run", *argv[1:]]) == 0
        return capsys.readouterr().out

    def refused(report: dict, args: list[str] = argv) -> str:
        (out / "results.json").write_text(json.dumps(report))
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and not (out / "runs").exists(), err
        return err

    assert "2 runs: 2 done, 0 to resume, 0 to start" in dry_run()
    assert main(argv) == 0  # nothing to run; the report is written again from the kept records
    assert (out / "results.json").read_text() == results and not (out / "runs").exists()
    assert (out / "table.md").read_text() == (bench["out"] / "table.md").read_text()
    assert main([a for a in argv if a != "diffail"]) == 0  # a smaller plan keeps the other runs' records
    assert (out / "results.json").read_text() == results
    report = json.loads(results)
    run = report["runs"][0]
    assert "--seed=0" in run["args"] and not any(a.startswith("--output_dir") for a in run["args"])
    run["status"] = "interrupted"  # its checkpoint went with its folder: it starts afresh
    assert "2 runs: 1 done, 0 to resume, 1 to start" in dry_run(report)
    run["status"] = "done"
    (out / "runs" / run["key"]).mkdir(parents=True)
    (out / "runs" / run["key"] / "train.log").write_text("")  # something of the folder is left: the folder decides
    assert "2 runs: 1 done, 0 to resume, 1 to start" in dry_run(report)
    shutil.rmtree(out / "runs")
    err = refused(report, bench_argv(out, bench["demos"], steps=400))
    assert "was made with" in err and "--steps=200" in err and ", not " in err and "--steps=400" in err
    run["args"] = None  # an older report: only the schedule is checked
    assert "was made with 200 steps, eval every 100, not 400 steps, eval every 100" in refused(
        report, bench_argv(out, bench["demos"], steps=400))
    report["tasks"]["hopper"]["episode_returns"][0] += 1
    assert "was made with another expert dataset for task 'hopper'" in refused(report)
    del run["steps"]
    assert "is not a bench report (a run record lacks 'steps')" in refused(report)
    assert "is not a bench report (KeyError" in refused({})


@pytest.mark.slow
def test_a_run_started_again_from_scratch_keeps_its_earlier_attempts(bench: dict, tmp_path: Path, capsys):
    """A clone's record of an unfinished run (no checkpoint) and a log of an attempt killed before its first
    checkpoint both survive the run being started again: in run.json at once, and in every report after."""
    out = tmp_path / "out"
    out.mkdir()
    report = json.loads((bench["out"] / "results.json").read_text())
    kept = report["runs"][0]
    kept["status"] = "interrupted"
    (out / "results.json").write_text(json.dumps(report))
    argv = bench_argv(out, bench["demos"])
    harness = planned(argv)
    run = next(r for r in harness.runs if r.key == kept["key"])
    proc, lock = harness.launch(run)
    proc.send_signal(signal.SIGTERM)
    harness.finish(run, proc.wait(), lock, interrupted=True)
    earlier = [{key: kept[key] for key in ("launches", "status", "evals", "analysis")}]
    folder = harness.run_dir(run)
    assert json.loads((folder / "run.json").read_text())["earlier_attempts"] == earlier
    own, train_args = argv[: argv.index("--")], argv[argv.index("--") :]

    def reported() -> dict:
        assert main([*own, "--report-only", *train_args]) == 0
        capsys.readouterr()
        return next(r for r in json.loads((out / "results.json").read_text())["runs"] if r["key"] == run.key)

    now = reported()
    assert now["earlier_attempts"] == earlier and now["status"] == "interrupted"
    assert [launch["state"] for launch in now["launches"]] == ["fresh"] and now["evals"] == []
    # before that attempt, the fixture's whole real attempt (fresh, then resume, evaluations at 100 and 200)
    finished = run_dir(bench["out"], run.variant)
    (folder / "train.log").write_text((finished / "train.log").read_text() + (folder / "train.log").read_text())
    record = json.loads((folder / "run.json").read_text())
    record["launches"] = json.loads((finished / "run.json").read_text())["launches"] + record["launches"]
    (folder / "run.json").write_text(json.dumps(record))
    now = reported()
    assert now["earlier_attempts"][0] == earlier[0] and len(now["earlier_attempts"]) == 2
    before = now["earlier_attempts"][1]
    assert before["status"] == "started again" and [e["step"] for e in before["evals"]] == [100, 200]
    assert [launch["state"] for launch in before["launches"]] == ["fresh", "resume"] and before["analysis"]
    assert [launch["state"] for launch in now["launches"]] == ["fresh"] and now["evals"] == []


def smoothed_max(curve: list[float]) -> float:
    """The reference's 4-point window with edge padding, written out: mean of x[i-1 .. i+2], indices clamped."""
    n = len(curve)
    return max(sum(curve[min(max(j, 0), n - 1)] for j in range(i - 1, i + 3)) / 4 for i in range(n))


@pytest.mark.slow
def test_table_and_plots_from_the_json(bench: dict):
    out = bench["out"]
    results = json.loads((out / "results.json").read_text())
    returns = json.loads((bench["demos"] / "meta" / "sd2ail.json").read_text())["episode_returns"]
    expert = results["tasks"]["hopper"]["expert_return"]
    assert expert == pytest.approx(np.mean(returns))
    table = (out / "table.md").read_text()
    for variant, label in zip(VARIANTS, ("SD2AIL", "DiffAIL"), strict=True):
        run = next(r for r in results["runs"] if r["variant"] == variant)
        curve = [e["return"] for e in run["evals"]]
        paper, final = smoothed_max(curve), float(np.mean(curve[-5:]))
        row = next(line for line in table.splitlines() if line.startswith(f"| Hopper-v5 | 1 | {label} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[3:9] == ["1 / 1 / 1", "200", f"{paper:.1f}", f"{paper / expert:.3f}", f"{final:.1f}",
                              f"{final / expert:.3f}"]
    for name in ("curves_hopper_traj1.png", "analysis_hopper_traj1.png", "discriminator_hopper_traj1.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_analysis_metrics_over_training(bench: dict):
    results = json.loads((bench["out"] / "results.json").read_text())
    runs = {r["variant"]: r for r in results["runs"]}
    first, *synthesized = runs["sd2ail"]["analysis"]  # logged at the first update (env step 50), before any synthesis
    assert first["env_steps"] == 50 and "fd_pseudo_real" not in first
    assert synthesized and all("fd_pseudo_real" in m for m in synthesized)
    assert not any("fd_pseudo_real" in m for m in runs["diffail"]["analysis"])  # DiffAIL has no pseudo-experts
    for variant, run in runs.items():
        assert len(run["analysis"]) >= 3 and all(-1 <= m["reward_env_corr"] <= 1 for m in run["analysis"])
        # fd_random_real, recomputed from the checkpoint: the 50 warm-up transitions vs the expert buffer
        last = run_dir(bench["out"], variant) / "train/checkpoints/last"
        state = load_file(str(last / "sd2ail_state/buffers.safetensors"))
        model = load_file(str(last / "pretrained_model/model.safetensors"))
        obs = (state["agent.obs"][:50] - model["obs_mean"]) / model["obs_std"]
        fd = analysis.frechet_distance(torch.cat([obs, state["agent.action"][:50]], -1), state["expert0.data"])
        assert all(m["fd_random_real"] == pytest.approx(fd, rel=1e-3) for m in run["analysis"]), variant
    row = next(r for r in results["table"] if r["variant"] == "SD2AIL")
    fd_pseudo = [m["fd_pseudo_real"] for m in synthesized]
    assert row["fd_pseudo_real"] == pytest.approx(np.mean(fd_pseudo[-5:]))


@pytest.mark.slow
def test_eta_anneals_over_the_lerobot_train_steps(bench: dict):
    """Without --policy.eta_anneal_steps, eta goes from 0.4 to 1.0 over --steps=200 (one update per env step)."""
    runs = json.loads((bench["out"] / "results.json").read_text())["runs"]
    for variant in VARIANTS:
        log = (run_dir(bench["out"], variant) / "train.log").read_text()
        lines = [dict(kv.split("=", 1) for kv in m.split()) for m in re.findall(r" sd2ail ((?:\w+=\S+ ?)+)", log)]
        seen = [(int(m["env_steps"]), float(m["eta"])) for m in lines if "eta" in m]
        assert len(seen) >= 3, variant
        kept = next(r["analysis"] for r in runs if r["variant"] == variant)  # results.json keeps every metric
        last = sorted(dict(seen).items())  # a step logged again after the resume keeps its last value
        assert [(m["env_steps"], m["eta"]) for m in kept if "eta" in m] == [(s, pytest.approx(e)) for s, e in last]
        for env_steps, eta in seen:  # update k runs at env step 50 + k (50 warm-up steps)
            assert eta == pytest.approx(0.4 + 0.6 * min(1.0, (env_steps - 50) / 200), abs=1e-3), (variant, env_steps)


@pytest.mark.slow
def test_discriminator_diagnostics_over_training(bench: dict):
    results = json.loads((bench["out"] / "results.json").read_text())
    runs = {r["variant"]: r for r in results["runs"]}
    for variant, run in runs.items():
        assert all(0 <= m["d_real"] <= 1 and 0 <= m["d_agent"] <= 1 for m in run["analysis"]), variant
    first, *synthesized = runs["sd2ail"]["analysis"]  # the first update comes before any synthesis
    assert "d_pseudo" not in first and "pseudo_admission_rate" not in first and "tau" not in first
    assert all(0 <= m["d_pseudo"] <= 1 and 0 <= m["pseudo_admission_rate"] <= 1 for m in synthesized)
    assert not any("d_pseudo" in m or "pseudo_admission_rate" in m for m in runs["diffail"]["analysis"])
    table = (bench["out"] / "table.md").read_text().split("## Discriminator diagnostics")[1]
    for variant, label in zip(VARIANTS, ("SD2AIL", "DiffAIL"), strict=True):
        d_real = np.mean([m["d_real"] for m in runs[variant]["analysis"]][-5:])
        row = next(r for r in results["table"] if r["variant"] == label)
        assert row["d_real"] == pytest.approx(d_real)
        line = next(x for x in table.splitlines() if x.startswith(f"| Hopper-v5 | 1 | {label} |"))
        assert line.split("|")[4].strip() == f"{d_real:.3f}"


@pytest.mark.slow
def test_changed_arguments_and_bad_inputs_are_one_line_errors(bench: dict, tmp_path: Path, capsys):
    demos = bench["demos"]
    cases = [
        (bench_argv(bench["out"], demos, steps=400),
         "was started with other arguments (--steps=200 where this command has --steps=400)"),
        ([*bench_argv(tmp_path, demos)[:5], "--variants", "sd3ail"], "unknown variant 'sd3ail' (known: sd2ail,"),
        ([*bench_argv(tmp_path, demos)[:5], "--tasks", "hoper"], "unknown task 'hoper'"),
        (["bench", "--out", str(tmp_path), "--dataset", f"hopper={tmp_path / 'none'}"], "no LeRobotDataset at"),
        (["bench", "--out", str(tmp_path), "--tasks", "walker2d", "--dataset", f"hopper={demos}"],
         "no expert dataset for task 'walker2d'"),
        ([*bench_argv(tmp_path, demos)[:3], "--dataset", f"hopper={demos}", "--trajectories", "16"],
         "has 4 episodes, fewer than the 16 trajectories"),
        ([*bench_argv(tmp_path, demos), "--steps=5"], "--steps=5: the bench sets this itself"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "runs").exists()
