"""`lerobot-sd2ail bench`: tasks x trajectories x variants (x T) x seeds, each a real, resumable lerobot-train run.

Layout of `--out`: `runs/<task>/traj<n>/<variant>[_T<t>]/seed<s>/` holds `run.json` (argv, status, each launch's
machine), `train.log` (every attempt's lerobot-train output, appended) and `train/` (lerobot-train's output_dir).
Evaluations and analysis metrics are read back from `train.log` (`bench_report`): lerobot-train reports evaluations
only on its console (and wandb). `results.json` is the durable record: a run with nothing left of its folder (runs/ is
large and need not be kept) keeps its record from there, and a finished one is not run again.
"""

from __future__ import annotations

import argparse
import fcntl
import functools
import hashlib
import json
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_sd2ail import internals
from lerobot_sd2ail.atomic_files import write_atomic
from lerobot_sd2ail.bench_inputs import (
    RESULTS_FILE,
    TASKS,
    Archive,
    BenchError,
    Expert,
    dataset_roots,
    load_archive,
    load_expert,
)
from lerobot_sd2ail.datasets import read_json
from lerobot_sd2ail.process import libc
from lerobot_sd2ail.train_args import check_train_args

VARIANTS: dict[str, tuple[str, list[str]]] = {  # name -> (table label, lerobot-train switches)
    "sd2ail": ("SD2AIL", []),
    "diffail": ("DiffAIL", ["--policy.use_pseudo_experts=false", "--policy.use_pedr=false"]),
    "pseudo-only": ("pseudo-only", ["--policy.use_pedr=false"]),
    "pedr-only": ("PEDR-only", ["--policy.use_pseudo_experts=false"]),
    "gail": ("GAIL (MLP D)", ["--policy.discriminator_type=mlp", "--policy.use_pedr=false"]),
    "bc": ("BC", ["--policy.behavior_cloning=true"]),
}
DIFFUSION_VARIANTS = ("sd2ail", "diffail", "pseudo-only", "pedr-only")  # the T axis applies to these only
OWN_FLAGS = ("--config_path", "--resume", "--output_dir", "--steps", "--eval_freq", "--save_freq", "--seed",
             "--dataset.")  # lerobot-train options the bench sets itself
RUN_FILE, LOG_FILE, TRAIN_DIR, LOCK_FILE = "run.json", "train.log", "train", ".lock"
RESUME_CONFIG = f"checkpoints/last/{internals.PRETRAINED_MODEL_DIR}/train_config.json"
PATH_FLAGS = ("--config_path=", "--dataset.root=", "--output_dir=")  # machine-dependent: left out of a record's args
POLL_S = 0.5


def machine() -> dict:
    """The machine a run is launched on (CPU, the harness's torch): other kernels, or no native bf16 (where the
    policy's default `disc_inference_precision=auto` means float32), change a run's last digits, and then its course."""
    import torch

    from lerobot_sd2ail.diffusion import native_bf16

    info = Path("/proc/cpuinfo")
    names = [line.split(":", 1)[1].strip() for line in (info.read_text().splitlines() if info.is_file() else [])
             if line.startswith("model name")]
    return {"cpu": names[0] if names else platform.processor() or platform.machine(), "torch": torch.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "native_bf16": native_bf16("cpu")}


def relative(path: Path | str, start: Path | None = None) -> str:
    """`path` relative to `start` (default: the working directory, the repository root for the bench): what result
    files record, so that they name no folder of the machine they were made on."""
    return os.path.relpath(Path(path).resolve(), (start or Path.cwd()).resolve())


@dataclass(frozen=True)
class Run:
    task: str
    trajectories: int
    variant: str
    seed: int
    diffusion_steps: int | None = None  # None: the preset's T (and the only choice for variants without diffusion)

    @property
    def key(self) -> str:
        t = f"_T{self.diffusion_steps}" if self.diffusion_steps is not None else ""
        return f"{self.task}/traj{self.trajectories}/{self.variant}{t}/seed{self.seed}"

    @property
    def label(self) -> str:
        t = f" (T={self.diffusion_steps})" if self.diffusion_steps is not None else ""
        return VARIANTS[self.variant][0] + t


@dataclass
class Bench:
    """The planned runs and how to start, resume and read each of them."""

    out: Path
    runs: list[Run]
    experts: dict[str, Expert]
    presets: dict[str, Path]
    steps: int | None = None  # None: the preset's
    eval_freq: int | None = None
    save_freq: int | None = None
    train_args: list[str] = field(default_factory=list)  # forwarded to every lerobot-train call
    archive: Archive = field(default_factory=Archive)

    def run_dir(self, run: Run) -> Path:
        return self.out / "runs" / run.key

    def schedule(self, run: Run) -> tuple[int, int]:
        """(steps, eval_freq) of a run."""
        preset = json.loads(self.presets[run.task].read_text())
        return self.steps or int(preset["steps"]), self.eval_freq or int(preset["eval_freq"])

    def command(self, run: Run) -> list[str]:
        """The lerobot-train argv that starts `run` from scratch."""
        expert = self.experts[run.task]
        steps, eval_freq = self.schedule(run)
        episodes = ",".join(str(i) for i in range(run.trajectories))
        argv = [_lerobot_train(), f"--config_path={self.presets[run.task]}", f"--dataset.repo_id={expert.repo_id}",
                f"--dataset.root={expert.root}", f"--dataset.episodes=[{episodes}]", f"--seed={run.seed}",
                f"--steps={steps}", f"--eval_freq={eval_freq}", f"--output_dir={self.run_dir(run) / TRAIN_DIR}"]
        argv += [f"--save_freq={self.save_freq}"] if self.save_freq else []
        argv += VARIANTS[run.variant][1]
        argv += [f"--policy.diffusion_steps={run.diffusion_steps}"] if run.diffusion_steps is not None else []
        return argv + self.train_args

    def check_commands(self) -> None:
        """Parse the command of each (task, variant, T) of the plan as lerobot-train would, before any run starts
        (seeds and trajectory counts change only the bench's own arguments)."""
        for run in {(r.task, r.variant, r.diffusion_steps): r for r in reversed(self.runs)}.values():
            check_train_args(self.command(run)[1:])

    def inputs(self, run: Run) -> dict[str, str]:
        """sha256 digests of what a run's arguments name but do not hold: the preset file, the expert returns."""
        returns = json.dumps(self.experts[run.task].returns).encode()
        return {"preset_sha256": hashlib.sha256(self.presets[run.task].read_bytes()).hexdigest(),
                "expert_returns_sha256": hashlib.sha256(returns).hexdigest()}

    def record(self, run: Run) -> dict:
        """The run's run.json ({} if there is none)."""
        path = self.run_dir(run) / RUN_FILE
        return read_json(path, BenchError) if path.is_file() else {}

    def check_record(self, run: Run, record: dict) -> None:
        """The run's run.json against the plan: the same lerobot-train arguments (its path may differ) and preset
        and expert returns; a checkpoint whose run.json records no arguments is an error."""
        folder = self.run_dir(run)
        if record.get("argv") is None:
            if (folder / TRAIN_DIR / RESUME_CONFIG).is_file():
                raise BenchError(f"run {run.key} has a checkpoint in {folder / TRAIN_DIR} but {folder / RUN_FILE} "
                                 f"records no arguments; remove {folder} to start it again, or use another --out")
            return
        made, asked = record["argv"][1:], self.command(run)[1:]
        if made != asked:
            then, now = [a for a in made if a not in asked], [a for a in asked if a not in made]
            differ = (f"{shlex.join(then) or 'nothing'} where this command has {shlex.join(now) or 'nothing'}"
                      if then or now else "the same ones in another order")
            raise BenchError(f"run {run.key} in {self.out} was started with other arguments ({differ}); "
                             "use another --out")
        self._check_inputs(run, record.get("inputs"), folder / RUN_FILE)

    def check_kept(self, run: Run, record: dict) -> None:
        """A run's record kept in results.json against the plan: one made with other arguments is an error (a record
        without `args` is checked on its schedule only, one without `inputs` on its arguments only)."""
        if record.get("args") is not None:
            made, asked = shlex.join(record["args"]), shlex.join(portable(self.command(run)))
        else:
            made, asked = (f"{steps} steps, eval every {freq}" for steps, freq in
                           ((record["steps"], record["eval_freq"]), self.schedule(run)))
        if made != asked:
            raise BenchError(f"run {run.key} in {self.out / RESULTS_FILE} was made with {made}, not {asked}; "
                             "use another --out")
        self._check_inputs(run, record.get("inputs"), self.out / RESULTS_FILE)

    def _check_inputs(self, run: Run, recorded: dict | None, where: Path) -> None:
        if recorded is None:
            return
        now, expert = self.inputs(run), self.experts[run.task]
        for key, what in (("preset_sha256", f"preset than {self.presets[run.task]}"),
                          ("expert_returns_sha256", f"expert dataset than {expert.root} (other episode returns)")):
            if recorded.get(key) != now[key]:
                raise BenchError(f"run {run.key} in {where} was made with another {what}; use another --out")

    def check_archive(self) -> None:
        """Every run kept in results.json outside the plan but of a planned task shares the plan's table rows, so it
        must match what the plan would run for its seed (checked before any run starts)."""
        planned = {run.key for run in self.runs}
        for key, record in self.archive.runs.items():
            if key in planned or record["task"] not in self.presets:
                continue
            run = Run(record["task"], record["trajectories"], record["variant"], record["seed"],
                      record["diffusion_steps"])
            if run.variant not in VARIANTS or run.key != key:
                raise BenchError(f"{self.out / RESULTS_FILE} is not a bench report (run record {key} names "
                                 f"{run.key})")
            self.check_kept(run, record)

    def archived(self, run: Run) -> dict | None:
        """The run's record in the last results.json if nothing of its folder is left (checked by `check_kept`)."""
        record, folder = self.archive.runs.get(run.key), self.run_dir(run)
        if record is None or any((folder / name).exists() for name in (RUN_FILE, LOG_FILE, TRAIN_DIR)):
            return None
        self.check_kept(run, record)
        return record

    def state(self, run: Run) -> str:
        """'done', 'resume' (a checkpoint exists) or 'fresh'; a run made with other arguments is an error."""
        if (archived := self.archived(run)) is not None:
            return "done" if archived["status"] == "done" else "fresh"  # an unfinished one lost its checkpoint
        record = self.record(run)
        self.check_record(run, record)
        if record.get("status") == "done":
            return "done"
        return "resume" if (self.run_dir(run) / TRAIN_DIR / RESUME_CONFIG).is_file() else "fresh"

    def _write_record(self, run: Run, **fields) -> None:
        write_atomic(self.run_dir(run) / RUN_FILE, json.dumps({**self.record(run), **fields}, indent=2) + "\n")

    def launch(self, run: Run) -> tuple[subprocess.Popen, int] | None:
        """Start (or resume) `run`; its lock is held by this process and the child until both have exited. None: the
        run was finished meanwhile (by another bench on the same --out)."""
        folder = self.run_dir(run)
        folder.mkdir(parents=True, exist_ok=True)
        lock = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(lock)
            raise BenchError(f"run {run.key} is in use by another process (a bench on {self.out}, or a lerobot-train "
                             "still writing its checkpoint); retry when it has exited") from None
        try:
            state, fields = self.state(run), {}
            if state == "done":
                os.close(lock)
                return None
            if state == "fresh":
                if (kept := self.archived(run)) is not None:  # the record of an attempt whose checkpoint is gone
                    fields["earlier_attempts"] = [*kept.get("earlier_attempts", []), attempt(kept)]
                shutil.rmtree(folder / TRAIN_DIR, ignore_errors=True)  # killed before its first checkpoint
                argv = fields["argv"] = self.command(run)
                fields["inputs"] = self.inputs(run)
            else:
                argv = [_lerobot_train(), f"--config_path={folder / TRAIN_DIR / RESUME_CONFIG}", "--resume=true"]
            now = time.strftime("%Y-%m-%d %H:%M:%S %z")
            launches = [*self.record(run).get("launches", []), {"state": state, "at": now, "machine": machine()}]
            self._write_record(run, **fields, status="started", launches=launches)
            with (folder / LOG_FILE).open("a") as log:
                start = "\n" if log.tell() and not _ends_with_newline(folder / LOG_FILE) else ""  # a killed run's bar
                log.write(f"{start}=== bench {state} {now}: {shlex.join(argv)}\n")
                log.flush()
                env = {"HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", **os.environ}
                proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                        pass_fds=(lock,), preexec_fn=_parent_death_hook())  # noqa: PLW1509 (prctl only)
        except BaseException:
            os.close(lock)
            raise
        print(f"{state:>6} {run.key} (pid {proc.pid})", flush=True)
        return proc, lock

    def finish(self, run: Run, returncode: int, lock: int, interrupted: bool) -> bool:
        """Record how the run ended; True if it finished."""
        status = "done" if returncode == 0 else "interrupted" if interrupted else "failed"
        self._write_record(run, status=status, returncode=returncode)
        os.close(lock)
        if status == "failed":
            print(f"failed {run.key} (exit {returncode}); see {self.run_dir(run) / LOG_FILE}", flush=True)
        return status == "done"

    def execute(self, jobs: int) -> list[Run]:
        """Run every unfinished run, `jobs` at a time; on SIGINT/SIGTERM/SIGHUP (or any error) the live runs write a
        checkpoint and stop, then the exception propagates (KeyboardInterrupt for the signals)."""
        todo = [run for run in self.runs if self.state(run) != "done"]
        active: dict[Run, tuple[subprocess.Popen, int]] = {}
        failed: list[Run] = []
        previous = {sig: signal.signal(sig, signal.default_int_handler) for sig in (signal.SIGTERM, signal.SIGHUP)}
        try:
            while todo or active:
                while todo and len(active) < jobs:
                    run = todo.pop(0)
                    if (started := self.launch(run)) is not None:
                        active[run] = started
                time.sleep(POLL_S)
                for run, (proc, lock) in list(active.items()):
                    if proc.poll() is not None:
                        del active[run]
                        if not self.finish(run, proc.returncode, lock, interrupted=False):
                            failed.append(run)
        except BaseException:
            self.stop(active)
            raise
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return failed

    def stop(self, active: dict[Run, tuple[subprocess.Popen, int]]) -> None:
        """SIGTERM to each live run (it finishes its update, writes a checkpoint, exits), recorded as interrupted once
        it has exited; another Ctrl-C, SIGTERM or SIGHUP meanwhile only says that the runs are stopping."""
        live = dict(active)

        def still_stopping(signum: int, frame: object) -> None:
            with suppress(OSError):  # no terminal left (SIGHUP): stopping goes on
                print(f"stopping: waiting for {len(live)} run(s) to write their checkpoints (SIGKILL stops without)",
                      file=sys.stderr, flush=True)

        held: dict[int, Any] = {}
        errors: list[BaseException] = []
        try:
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                held[sig] = signal.signal(sig, still_stopping)
            for proc, _ in live.values():
                proc.send_signal(signal.SIGTERM)
            for run, (proc, lock) in active.items():
                try:  # one record that cannot be written does not leave the other runs unrecorded
                    self.finish(run, proc.wait(), lock, interrupted=True)
                except Exception as e:  # noqa: BLE001 (re-raised below)
                    errors.append(e)
                del live[run]
        finally:
            for sig, handler in held.items():
                signal.signal(sig, handler)
        if errors:
            raise errors[0]


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


def attempt(record: dict) -> dict:
    """What a run record keeps of an earlier attempt of the run: its launches, how it ended, its evaluations and
    logged metrics."""
    return {key: record.get(key) for key in ("launches", "status", "evals", "analysis")}


def _lerobot_train() -> str:
    local = Path(sys.executable).parent / "lerobot-train"
    found = str(local) if local.is_file() else shutil.which("lerobot-train")
    if found is None:
        raise BenchError("lerobot-train is not on PATH (install lerobot)")
    return found


_PR_SET_PDEATHSIG = 1


def _parent_death_hook() -> Callable[[], None] | None:
    """For the child between fork and exec: get SIGTERM (checkpoint and exit) if the harness dies without stopping it
    (Linux). prctl is resolved here, in the parent: the child only calls it."""
    glibc = libc()
    return None if glibc is None else functools.partial(glibc.prctl, _PR_SET_PDEATHSIG, signal.SIGTERM)


def plan(args: argparse.Namespace) -> Bench:
    """The Bench of parsed CLI arguments; every bad input is a BenchError."""
    for kind, names, known in (("task", args.tasks, TASKS), ("variant", args.variants, VARIANTS)):
        unknown = [name for name in names if name not in known]
        if unknown:
            raise BenchError(f"unknown {kind} '{unknown[0]}' (known: {', '.join(known)})")
    train_args = args.train_args[1:] if args.train_args[:1] == ["--"] else args.train_args
    own = [a for a in train_args if a.startswith(OWN_FLAGS)]
    if own:
        raise BenchError(f"{own[0]}: the bench sets this itself (use its own options, e.g. --steps)")
    labelled = {flag.split("=", 1)[0] for _, flags in VARIANTS.values() for flag in flags}
    labelled |= {"--policy.diffusion_steps"} if args.diffusion_steps else set()
    clash = [a for a in train_args if a.split("=", 1)[0] in labelled]
    if clash:
        raise BenchError(f"{clash[0]}: the bench's variants (or --diffusion-steps) set this, and a switch after -- "
                         "would change what a row's label says it ran")
    roots = dataset_roots(args.dataset, args.tasks)
    presets = {t: (args.configs / f"sd2ail_{t}.json").resolve() for t in args.tasks}
    for task, preset in presets.items():
        if not preset.is_file():
            raise BenchError(f"no preset {preset} for task '{task}' (run from the repository root or pass --configs)")
    experts = {t: load_expert(t, roots[t], max(args.trajectories)) for t in args.tasks}
    t_axis = args.diffusion_steps or [None]
    runs = [Run(task, n, variant, seed, t)  # seed-major: every variant has a first seed before any has a second
            for seed in args.seeds for task in args.tasks for n in args.trajectories for variant in args.variants
            for t in (t_axis if variant in DIFFUSION_VARIANTS else [None])]
    runs = list(dict.fromkeys(runs))
    out = args.out.resolve()
    archive = load_archive(out, experts)
    bench = Bench(out, runs, experts, presets, args.steps, args.eval_freq, args.save_freq, train_args, archive)
    bench.check_archive()
    return bench


def portable(argv: list[str]) -> list[str]:
    """A lerobot-train argv without the program and the machine's paths: what a kept record is checked against."""
    return [a for a in argv[1:] if not a.startswith(PATH_FLAGS)]
