"""Every shell command in README.md, docs/ and the benchmark reports runs or parses as written; the repository speaks
only of the software.

Commands that are cheap run (training with a small `--steps`, evaluation with one episode, `record` with one short
episode, `synthesize` of a local checkpoint with few samples and `--tau 0` (the test's checkpoint is barely
trained), `bench` with `--dry-run`), each into a fresh output folder; the others are parsed by their own CLI:
draccus (with LeRobot's config validation) for lerobot-train / lerobot-eval, argparse for lerobot-sd2ail and the
benchmark scripts, `bash -n` for shell scripts. Paths under `outputs/` are redirected to a temporary folder and
`${HF_USER}` reads `user`.
"""

import argparse
import json
import os
import re
import runpy
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "benchmarks").glob("**/README.md"))]
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", "HF_USER": "user"}
TRAIN_SMALL = ["--steps=40", "--policy.warmup_steps=20", "--eval_freq=40", "--save_freq=40", "--log_freq=20",
               "--policy.log_freq=20", "--eval.n_episodes=1", "--eval.batch_size=1", "--env.render_every=0"]
SYNTHESIZE_SMALL = ["--num-samples", "20", "--tau", "1e-6"]
EVAL_SMALL = ["--eval.n_episodes=1", "--eval.batch_size=1", "--env.render_every=0"]
SHELL_SETUP = {"cd", "source", "export"}
# words about how the software was made (see README, Development); spelled so that this file does not match itself
PROCESS_WORDS = re.compile(r"\bsess" r"ions?\b|\bissue [0-9]+|\bissu" r"e's\b|this v" r"m\b|measured h" r"ere",
                           re.IGNORECASE)
BINARY = (".png", ".parquet", ".safetensors", ".mp4")


@dataclass(frozen=True)
class Command:
    source: str  # file:line
    argv: tuple[str, ...]
    env: tuple[tuple[str, str], ...]

    @property
    def program(self) -> str:
        return self.argv[0]


def shell_commands(path: Path) -> list[Command]:
    """The commands of a file's ```bash blocks: continuation lines joined, comments dropped, `A && B` split, leading
    `VAR=value` assignments kept as the command's environment."""
    commands, lines, start = [], None, 0
    for number, line in enumerate(path.read_text().splitlines(), 1):
        stripped = line.strip()
        if lines is None:
            if stripped.startswith("```bash"):
                lines, start = [], number
            continue
        if stripped.startswith("```"):
            text = re.sub(r"\\\n", " ", "\n".join(lines))
            for offset, chunk in enumerate(text.splitlines()):
                for part in re.split(r"\s&&\s", chunk):
                    argv = shlex.split(part, comments=True)
                    env = []
                    while argv and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", argv[0]):
                        env.append(tuple(argv.pop(0).split("=", 1)))
                    if argv:
                        source = f"{path.relative_to(ROOT)}:{start + 1 + offset}"
                        commands.append(Command(source, tuple(argv), tuple(env)))
            lines = None
        else:
            lines.append(line)
    assert lines is None, f"{path}: unclosed code block from line {start}"
    return commands


COMMANDS = [c for path in DOCS for c in shell_commands(path)]


def resolved(command: Command, out: Path) -> list[str]:
    """The argv with `outputs/` redirected to `out` and `${HF_USER}` expanded."""
    return [os.path.expandvars(a.replace("outputs/", f"{out}/")).replace("${HF_USER}", "user")
            for a in command.argv]


def fresh(argv: list[str], out: Path, name: str) -> list[str]:
    """The argv with its output folder (`--output_dir=`, `--root`) moved to a new folder under `out`."""
    new = out / "fresh" / re.sub(r"\W", "_", name)
    argv = [f"--output_dir={new}" if a.startswith("--output_dir=") else a for a in argv]
    return [str(new) if i and argv[i - 1] == "--root" else a for i, a in enumerate(argv)]


def run(argv: list[str], env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    done = subprocess.run(argv, cwd=ROOT, env={**ENV, **(env or {})}, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{shlex.join(argv)} failed ({done.returncode}):\n{done.stdout[-2000:]}\n" \
                                 f"{done.stderr[-4000:]}"
    return done


class Parsed(Exception):  # noqa: N818  (raised instead of running the script)
    pass


def parse_script(script: Path, args: list[str], monkeypatch) -> argparse.Namespace:
    """Parse a benchmark script's arguments with its own argparse parser, without running it."""
    parse_args = argparse.ArgumentParser.parse_args

    def parse_only(self, args=None, namespace=None):
        raise Parsed(parse_args(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_only)
    monkeypatch.setattr(sys, "argv", [str(script), *args])
    monkeypatch.syspath_prepend(str(script.parent))  # as `python <script>` does: its folder's modules import
    with pytest.raises(Parsed) as parsed:
        runpy.run_path(str(script), run_name="__main__")
    return parsed.value.args[0]


def parse_lerobot(program: str, args: list[str], monkeypatch) -> object:
    """Parse lerobot-train / lerobot-eval arguments as those programs do (plugins, draccus, LeRobot's validation)."""
    from lerobot.configs import parser
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_sd2ail  # noqa: F401  (registers sd2ail and mujoco, as the plugin loader does)
    from lerobot_sd2ail.train_args import sources_read_once

    if program == "lerobot-train":
        @parser.wrap()
        def check(cfg: TrainPipelineConfig) -> TrainPipelineConfig:
            cfg.validate()
            return cfg
    else:
        @parser.wrap()
        def check(cfg: EvalPipelineConfig) -> EvalPipelineConfig:
            return cfg

    monkeypatch.setattr(sys, "argv", [program, *args])
    with sources_read_once():  # the same parse, without draccus re-reading a class's source for each field
        return check()


README = [c for c in COMMANDS if c.source.startswith("README.md")]
QUICK = next(c for c in README if c.program == "lerobot-train" and "--output_dir=outputs/quick" in c.argv)
SYNTHESIZE = next(c for c in README if c.argv[:2] == ("lerobot-sd2ail", "synthesize")  # from the QUICK run
                  and any(a.startswith("--policy.path=outputs/quick/") for a in c.argv))
WRITTEN_BY = {QUICK: "checkpoints/last/pretrained_model/model.safetensors", SYNTHESIZE: "meta/info.json"}


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> Path:
    """The temporary `outputs/`, holding a small real run of the README's main job (for commands that need a
    checkpoint) and a small pseudo-expert dataset synthesised from it: QUICK and SYNTHESIZE, run as written."""
    out = tmp_path_factory.mktemp("outputs")
    run([str(BIN / "lerobot-train"), *resolved(QUICK, out)[1:], *TRAIN_SMALL], dict(QUICK.env))
    run([str(BIN / "lerobot-sd2ail"), *resolved(SYNTHESIZE, out)[1:], *SYNTHESIZE_SMALL], dict(SYNTHESIZE.env))
    return out


def output_folder(argv: list[str]) -> Path:
    """The folder a command writes: its `--output_dir=` or `--root`."""
    for i, a in enumerate(argv):
        if a.startswith("--output_dir="):
            return Path(a.removeprefix("--output_dir="))
        if a == "--root":
            return Path(argv[i + 1])
    raise AssertionError(f"no output folder in {shlex.join(argv)}")


def ran_by_outputs(command: Command, out: Path) -> bool:
    """Whether `outputs` ran this command as written, the same small run its check would repeat; if so, what it
    writes must be in its output folder."""
    if command not in WRITTEN_BY:
        return False
    written = output_folder(resolved(command, out)) / WRITTEN_BY[command]
    assert written.is_file(), f"{command.source}: {written} was not written"
    return True


def run_and_find(argv: list[str], env: dict[str, str], written: str) -> None:
    """Run a command that writes `written` into its output folder; it must be there afterwards."""
    run(argv, env)
    assert (output_folder(argv) / written).is_file(), f"{shlex.join(argv)} wrote no {written}"


def check(command: Command, out: Path, monkeypatch) -> str:
    """Run or parse one command; returns how it was checked."""
    argv, env = resolved(command, out), dict(command.env)
    program = command.program
    if program == "lerobot-train":
        resumes = "--resume=true" in argv
        trains = not resumes and not any(a.startswith("--policy.repo_id=") for a in argv)
        argv = argv if resumes else fresh(argv, out, command.source)
        parse_lerobot(program, argv[1:] + (TRAIN_SMALL if trains else []), monkeypatch)
        if trains and ran_by_outputs(command, out):
            return "ran (by the outputs fixture)"
        if trains:
            run_and_find([str(BIN / program), *argv[1:], *TRAIN_SMALL], env, WRITTEN_BY[QUICK])
            return "ran"
        return "parsed"
    if program == "lerobot-eval":
        policy = next(a.split("=", 1)[1] for a in argv if a.startswith("--policy.path="))
        if Path(policy).is_dir():
            parse_lerobot(program, argv[1:], monkeypatch)
            run_and_find([str(BIN / program), *fresh(argv, out, command.source)[1:], *EVAL_SMALL], env,
                         "eval_info.json")
            return "ran"
        local = f"--policy.path={out / 'quick/checkpoints/last/pretrained_model'}"  # a Hub id: offline, its twin
        parse_lerobot(program, [local if a.startswith("--policy.path=") else a for a in argv[1:]], monkeypatch)
        return "parsed"
    if program == "lerobot-sd2ail":
        from lerobot_sd2ail.cli import build_parser

        args = build_parser().parse_args(argv[1:])
        verb, root = argv[1], getattr(args, "root", None)
        if verb == "record" and root is not None and Path(root).is_relative_to(out):
            run_and_find([str(BIN / program), *fresh(argv, out, command.source)[1:], "--episodes", "1", "--max-steps",
                          "20"], env, WRITTEN_BY[SYNTHESIZE])
            return "ran"
        if verb == "synthesize" and Path(args.policy_path).is_dir() and not args.push_to_hub:
            if ran_by_outputs(command, out):
                return "ran (by the outputs fixture)"
            run_and_find([str(BIN / program), *fresh(argv, out, command.source)[1:], *SYNTHESIZE_SMALL], env,
                         WRITTEN_BY[SYNTHESIZE])
            return "ran"
        if verb == "bench":  # --dry-run among the bench's own options, before any `--` (lerobot-train's arguments)
            own = argv[1:argv.index("--")] if "--" in argv else argv[1:]
            rest = argv[1 + len(own):]
            run([str(BIN / program), *own, *([] if "--dry-run" in own else ["--dry-run"]), *rest], env)
            return "ran (--dry-run)"
        return "parsed"
    if program == "python" and argv[1:3] == ["-m", "pytest"]:
        run([sys.executable, *argv[1:], "--collect-only", "-q", "-p", "no:cacheprovider"], env)
        return "collected"
    if program == "python" and argv[1:3] == ["-m", "ruff"]:
        run([sys.executable, *argv[1:]], env)
        return "ran"
    if program == "python" and argv[1].endswith(".py"):
        parse_script(ROOT / argv[1], argv[2:], monkeypatch)
        return "parsed"
    if program == "pip":
        assert argv[1:3] == ["install", "-e"], argv
        extras = re.fullmatch(r"\.(?:\[(.+)\])?", argv[3]).group(1)
        known = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
        assert all(e in known for e in (extras or "").split(",") if e), f"unknown extras {extras}"
        return "extras checked"
    if program.endswith(".sh"):
        run(["bash", "-n", program])
        return "parsed"
    assert program in SHELL_SETUP, f"no check for the program of {command.source}: {program}"
    return "setup"


@pytest.mark.slow
@pytest.mark.parametrize("command", COMMANDS, ids=[c.source for c in COMMANDS])
def test_documented_command_runs_or_parses(command: Command, outputs: Path, monkeypatch):
    assert check(command, outputs, monkeypatch)


def test_documents_have_commands_and_every_program_is_checked():
    programs = {c.program for c in COMMANDS}
    assert {"lerobot-train", "lerobot-eval", "lerobot-sd2ail", "pip"} <= programs
    assert all(c.program in {"lerobot-train", "lerobot-eval", "lerobot-sd2ail", "pip", "python", *SHELL_SETUP}
               or c.program.endswith(".sh") for c in COMMANDS), programs


def test_readme_training_commands_need_no_repo_id(monkeypatch):
    """The README's training commands parse and validate without a Hub repo id (push_to_hub is off without one)."""
    from lerobot.configs.train import TrainPipelineConfig

    readme = [c for c in COMMANDS if c.source.startswith("README.md") and c.program == "lerobot-train"
              and not any(a.startswith("--policy.repo_id=") for a in c.argv)]
    assert len(readme) >= 2
    for command in readme:
        cfg = parse_lerobot("lerobot-train", resolved(command, Path("/nonexistent"))[1:], monkeypatch)
        assert isinstance(cfg, TrainPipelineConfig) and cfg.policy.push_to_hub is False


def test_documented_hub_commands_push(monkeypatch):
    """Every documented lerobot-train command with a Hub repo id pushes at the end (a preset does not turn it off)."""
    from lerobot.configs.train import TrainPipelineConfig

    hub = [c for c in COMMANDS
           if c.program == "lerobot-train" and any(a.startswith("--policy.repo_id=") for a in c.argv)]
    assert hub
    for command in hub:
        argv = resolved(command, Path("/nonexistent"))[1:]
        cfg = parse_lerobot("lerobot-train", argv, monkeypatch)
        assert isinstance(cfg, TrainPipelineConfig) and cfg.policy.push_to_hub is True, command.source


@pytest.mark.parametrize("preset", sorted((ROOT / "configs").glob("*.json")), ids=lambda p: p.name)
def test_every_preset_parses_and_validates_as_lerobot_train_reads_it(preset: Path, monkeypatch):
    from lerobot.configs.train import TrainPipelineConfig

    dataset = json.loads(preset.read_text())["dataset"]
    root = [] if dataset.get("root") else [f"--dataset.root={ROOT / 'data' / dataset['repo_id'].split('/')[1]}"]
    cfg = parse_lerobot("lerobot-train", [f"--config_path={preset}", *root], monkeypatch)  # the bundled experts
    assert isinstance(cfg, TrainPipelineConfig) and cfg.policy.type == "sd2ail" and cfg.policy.push_to_hub is False
    assert cfg.batch_size == 1 and cfg.num_workers == 0  # the in-memory buffers feed the updates


def tracked_files() -> list[str]:
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                            text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    return [f for f in listed.stdout.splitlines() if (ROOT / f).is_file()]


def test_repository_speaks_only_of_the_software():
    """No word about how it was made in any file name or text file (JSON text fields included)."""
    found = []
    for name in tracked_files():
        if PROCESS_WORDS.search(name):
            found.append(name)
        if not name.endswith(BINARY):
            for number, line in enumerate((ROOT / name).read_text(errors="replace").splitlines(), 1):
                if PROCESS_WORDS.search(line):
                    found.append(f"{name}:{number}: {line.strip()[:120]}")
    assert not found, "\n".join(found)


def test_result_files_hold_no_absolute_paths():
    """The files the bench harness, bench_components.py, bench_synthesize.py, probe_discriminator.py and
    quick_start.py write, and the reports, name paths relative to the repository or to the bench's --out."""
    absolute = re.compile(r"""(?:^|[\s"'=])/(?:work|tmp|home|root|Users|mnt|var)/""")
    results = ROOT / "benchmarks" / "results"
    files = [*results.glob("**/*.md"), *results.glob("*/results.json"), *results.glob("*/probes/*.json"),
             *results.glob("components*.json"), *results.glob("synthesize*.json"),
             *results.glob("throughput/*.json"), *results.glob("quick_start/*")]
    assert len(files) > 20
    found = [f"{f.relative_to(ROOT)}:{n}" for f in files
             for n, line in enumerate(f.read_text().splitlines(), 1) if absolute.search(line)]
    assert not found, found


def test_card_templates_live_at_the_top_level_and_ship_with_the_package():
    from importlib.resources import files

    for card in ("model_card.md", "dataset_card.md"):
        assert (ROOT / "hub_cards" / card).is_file()
        packaged = files("lerobot_sd2ail").joinpath("hub_cards", card)
        assert packaged.read_bytes() == (ROOT / "hub_cards" / card).read_bytes()


@pytest.mark.slow
def test_a_built_wheel_ships_the_card_templates(tmp_path):
    """A normal (non-editable) install of the wheel renders both cards from its own copy of hub_cards/. Built from a
    copy of the checkout: a build writes build/ and *.egg-info into its source folder, and the checkout is on the
    PYTHONPATH of the tests running beside this one."""
    pytest.importorskip("setuptools", minversion="77")
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", "data", "outputs", "runs", "build", "*.egg-info", "__pycache__", ".pytest_cache"))
    run([sys.executable, "-m", "pip", "wheel", str(source), "--no-deps", "--no-build-isolation", "-q", "-w",
         str(tmp_path / "wheel")])
    wheel = next((tmp_path / "wheel").glob("*.whl"))
    run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(tmp_path / "site"), str(wheel)])
    probe = ("import lerobot_sd2ail, importlib.resources as r, pathlib, sys; "
             "assert pathlib.Path(lerobot_sd2ail.__file__).is_relative_to(sys.argv[1]), lerobot_sd2ail.__file__; "
             "[print(r.files('lerobot_sd2ail').joinpath('hub_cards', c).read_text()) "
             "for c in ('model_card.md', 'dataset_card.md')]")
    done = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "site")], cwd=tmp_path, capture_output=True,
                          text=True, env={**ENV, "PYTHONPATH": str(tmp_path / "site")})
    assert done.returncode == 0, done.stderr[-3000:]
    for card in ("model_card.md", "dataset_card.md"):
        assert (ROOT / "hub_cards" / card).read_text() in done.stdout
