"""Bad input to every command: `lerobot-sd2ail` verbs (in-process), real lerobot-train and lerobot-eval processes.

Each case asserts the one error line, the exit status, and that nothing on disk changed (every file under the test's
folder and the demo dataset, byte for byte; no output folder)."""

import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import DEMO_REPO_ID, local_files
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from source_files import d4rl_arrays, minari_episode, write_h5, write_minari
from test_train import BIN, ENV, TINY

from lerobot_sd2ail.cli import main

TASK = "Hopper-v5"
REPO_ID = "test/hopper"
POLICY = f"{__name__}:tanh_policy"
EXPERTS = Path(__file__).parent.parent / "data" / "experts"
SD2AIL_HOPPER = Path(__file__).parent.parent / "data" / "sd2ail" / "hopper"
HOPPER_EXPERT = Path(__file__).parent.parent / "data" / "hopper_expert"
TAU = "argument --tau: must be a number in (0, 1) (D lies in (0, 1)), got "
D4RL_EPISODES = ((0, 7), (7, 15), (15, 25))  # source_files.d4rl_arrays: a terminal at 6, a timeout at 14


def tanh_policy(observation: np.ndarray) -> np.ndarray:
    return np.tanh(3.0 * observation[:3])


def four_dim_policy(observation: np.ndarray) -> np.ndarray:
    return np.zeros(4)


def nan_policy(observation: np.ndarray) -> np.ndarray:
    return np.full(3, np.nan)


def strong_policy(observation: np.ndarray) -> np.ndarray:
    """Five times Hopper's action bound (-1, 1) on the second joint."""
    return np.array([0.0, 5.0, 0.0])


def snapshot(*roots: Path) -> dict[str, bytes]:
    return {f"{root}/{name}": data for root in roots for name, data in local_files(root).items()}


def out(tmp: Path) -> list[str]:
    return ["--task", TASK, "--repo-id", REPO_ID, "--root", str(tmp / "out" / "ds")]


def d4rl(tmp: Path, change=None) -> list[str]:
    arrays = d4rl_arrays()
    if change is not None:
        change(arrays)
    return ["convert", "--source", str(write_h5(tmp / "bad.hdf5", arrays)), *out(tmp)]


def record(policy: str, *extra: str) -> callable:
    return lambda tmp: ["record", "--policy.path", policy, "--episodes", "1", *extra, *out(tmp)]


def record_from_a_copy(source: Path, change: Callable[[Path], None]) -> Callable[[Path], list[str]]:
    """record from a copy of the checkpoint folder `source` changed in place by `change`."""
    def argv(tmp: Path) -> list[str]:
        checkpoint = tmp / "checkpoint"
        shutil.copytree(source, checkpoint)
        change(checkpoint)
        return record(str(checkpoint))(tmp)
    return argv


def with_task_kwargs(checkpoint: Path) -> None:
    config = json.loads((checkpoint / "config.json").read_text())
    (checkpoint / "config.json").write_text(json.dumps({**config, "env_task_kwargs": {"reset_noise_scale": 0.01}}))


def synthesize(*extra: str) -> callable:
    return lambda tmp: ["synthesize", "--policy.path", str(EXPERTS / "hopper"), "--num-samples", "10", "--repo-id",
                        "test/synth", "--root", str(tmp / "out" / "ds"), *extra]


def synthesize_from_a_changed_copy(name: str, change: Callable[[str], str]) -> Callable[[Path], list[str]]:
    """synthesize from a copy of the bundled SD2AIL checkpoint whose file `name` is rewritten by `change`."""
    def argv(tmp: Path) -> list[str]:
        checkpoint = tmp / "checkpoint"
        shutil.copytree(SD2AIL_HOPPER, checkpoint)
        (checkpoint / name).write_text(change((checkpoint / name).read_text()))
        return ["synthesize", "--policy.path", str(checkpoint), "--num-samples", "10", "--repo-id", "test/synth",
                "--root", str(tmp / "out" / "ds"), "--expert-dataset", str(HOPPER_EXPERT)]
    return argv


def strong_actions(arrays: dict) -> None:
    arrays["actions"] = arrays["actions"] * 5.0


def worst_action() -> str:
    """Where `strong_actions` goes furthest out of [-1, 1], located by hand in D4RL_EPISODES."""
    actions = d4rl_arrays()["actions"].astype(np.float64) * 5.0
    excess = np.abs(actions) - 1.0
    frame, dim = np.unravel_index(np.argmax(excess), excess.shape)
    episode = next(i for i, (s, e) in enumerate(D4RL_EPISODES) if s <= frame < e)
    outside = int((excess > 1e-5 * 2).any(axis=1).sum())
    value = float(np.float32(actions[frame, dim]))
    return (f"action has {outside} frames outside the Hopper-v5 action bounds, the worst at frame "
            f"{frame - D4RL_EPISODES[episode][0]} of episode {episode}: action[{dim}] = {value:.6g}, bounds [-1, 1] "
            "(--clip-actions clips them to the bounds)")


def minari_with_metadata(tmp: Path, metadata_text: str) -> list[str]:
    source = write_minari(tmp / "minari", [minari_episode(3, 0), minari_episode(4, 1)])
    (source / "data" / "metadata.json").write_text(metadata_text)
    return ["convert", "--source", str(source), *out(tmp)]


def best_episode_out_of_bounds(arrays: dict) -> None:
    """Episode 2 (frames 15-24) earns the most and has action[0] = 5 at its frame 5."""
    arrays["rewards"][15:25] += 10.0
    arrays["actions"][20, 0] = 5.0


def not_hdf5(tmp: Path) -> list[str]:
    (tmp / "notes.txt").write_text("mine")
    return ["convert", "--source", str(tmp / "notes.txt"), *out(tmp), "--task", "Hopperr-v5"]


def one_frame_first_episode(arrays: dict) -> None:
    arrays["terminals"][0] = True


def not_a_dataset(tmp: Path) -> list[str]:
    (tmp / "folder").mkdir()
    (tmp / "folder" / "notes.txt").write_text("mine")
    return ["push", "--root", str(tmp / "folder"), "--repo-id", "user/x"]


def set_nan(arrays: dict) -> None:
    arrays["observations"][5, 2] = np.nan


CLI_CASES = {
    # convert
    "wrong obs dim": (lambda tmp: d4rl(tmp, lambda a: a.update(observations=np.zeros((25, 12)))), 2,
                      "error: observation.state has dim 12 but Hopper-v5 observations have dim 11"),
    "missing action": (lambda tmp: d4rl(tmp, lambda a: a.pop("actions")), 2,
                       "has no 'actions' (found: next_observations, observations, rewards, terminals, timeouts)"),
    "nan": (lambda tmp: d4rl(tmp, set_nan), 2,
            "error: observation.state has 1 frames with NaN/inf values, the first at frame 5 of episode 0"),
    "empty episode": (lambda tmp: ["convert", "--source", str(write_minari(
        tmp / "minari", [minari_episode(3, 0, terminated=True), minari_episode(0, 1), minari_episode(2, 2)])),
        *out(tmp)], 2, "error: episode 1 is empty (0 frames)"),
    "1-frame episode": (lambda tmp: d4rl(tmp, one_frame_first_episode), 2,
                        "error: episode 0 has 1 frame; expert episodes need at least 2 (1 episode shorter)"),
    "actions 5x out of bounds": (lambda tmp: d4rl(tmp, strong_actions), 2, f"error: {worst_action()}"),
    "unknown task": (lambda tmp: [*d4rl(tmp), "--task", "Hopperr-v5"], 2,
                     "error: unknown task 'Hopperr-v5': not a registered Gymnasium environment"),
    "task kwargs with a list": (lambda tmp: [*d4rl(tmp), "--task-kwargs", '{"healthy_z_range": [0.7, 2.0]}'], 2,
                                "argument --task-kwargs: task kwargs are numbers, booleans or strings; "
                                "healthy_z_range is [0.7, 2.0]"),
    "task kwargs with a time limit": (lambda tmp: [*d4rl(tmp), "--task-kwargs", '{"max_episode_steps": 50}'], 2,
                                      "argument --task-kwargs: max_episode_steps is gym.make's time limit"),
    "bad task kwargs": (lambda tmp: [*d4rl(tmp), "--task-kwargs", '{"bogus": 1}'], 2,
                        "error: Hopper-v5 does not accept task kwargs {'bogus': 1}"),
    "task kwargs the task refuses": (lambda tmp: [*d4rl(tmp), "--task-kwargs", '{"frame_skip": 0}'], 2,
                                   "error: Hopper-v5 does not accept task kwargs {'frame_skip': 0}: "),
    "task kwargs with a render option": (lambda tmp: [*d4rl(tmp), "--task-kwargs", '{"width": 64}'], 2,
                                         "argument --task-kwargs: width is set by the env's own rendering"),
    "unknown task, before the source is read": (not_hdf5, 2,
                                                "error: unknown task 'Hopperr-v5': not a registered Gymnasium"),
    "minari metadata not JSON": (lambda tmp: minari_with_metadata(tmp, "{bad"), 2,
                                 "metadata.json is not valid JSON (Expecting property name enclosed in double quotes"),
    "minari env_spec not JSON": (lambda tmp: minari_with_metadata(tmp, json.dumps({"env_spec": "{bad"})), 2,
                                 "metadata.json: env_spec is not a JSON object (Expecting property name"),
    "minari recorded on another env": (lambda tmp: minari_with_metadata(tmp, json.dumps(
        {"env_spec": json.dumps({"id": "Walker2d-v5"})})), 2, "(its env_spec), not on Hopper-v5"),
    "keep-best names the source episode": (
        lambda tmp: [*d4rl(tmp, best_episode_out_of_bounds), "--keep-best", "1"], 2,
        "the worst at frame 5 of episode 2: action[0] = 5, bounds [-1, 1]"),
    "keep too many": (lambda tmp: [*d4rl(tmp), "--keep-best", "4"], 2, "error: --keep-best 4 but"),
    "keep none": (lambda tmp: [*d4rl(tmp), "--keep-best", "0"], 2,
                  "argument --keep-best: must be an integer >= 1, got 0"),
    # record
    "bad policy spec": (record("no_such_thing"), 2,
                        "error: --policy.path no_such_thing is neither a checkpoint folder nor module:function"),
    "missing module": (record("no_such_module:act"), 2, "error: --policy.path no_such_module:act: no module named "
                                                        "'no_such_module'"),
    "wrong action shape": (record(f"{__name__}:four_dim_policy"), 2,
                           "error: policy returned an action of shape (4,) and dtype float64 at episode 0 step 0 "
                           "but Hopper-v5 actions have shape (3,)"),
    "checkpoint of another task": (lambda tmp: [*record(str(EXPERTS / "halfcheetah"))(tmp), "--task", "Walker2d-v5"], 2,
                                   f"error: policy {EXPERTS / 'halfcheetah'} was trained on HalfCheetah-v5, not "
                                   "Walker2d-v5: record with --task HalfCheetah-v5"),
    "checkpoint of other task kwargs": (record_from_a_copy(SD2AIL_HOPPER, with_task_kwargs), 2,
                                        "was trained on Hopper-v5 with task kwargs {'reset_noise_scale': 0.01}, not "
                                        "{}: record with --task-kwargs '{\"reset_noise_scale\": 0.01}'"),
    "nan action": (record(f"{__name__}:nan_policy"), 2,
                   "error: policy returned a non-finite action [nan, nan, nan] at episode 0 step 0"),
    "action 5.0": (record(f"{__name__}:strong_policy"), 2,
                   "error: policy returned an action outside the Hopper-v5 action bounds at episode 0 step 0: "
                   "action[1] = 5, bounds [-1, 1] (--clip-actions clips actions to the bounds)"),
    "no deterministic": (record(POLICY, "--deterministic"), 2,
                         f"error: --deterministic: {POLICY} takes no 'deterministic' argument"),
    "zero episodes": (lambda tmp: ["record", "--policy.path", POLICY, "--episodes", "0", *out(tmp)], 2,
                      "argument --episodes: must be an integer >= 1, got 0"),
    "text episodes": (lambda tmp: ["record", "--policy.path", POLICY, "--episodes", "two", *out(tmp)], 2,
                      "argument --episodes: must be an integer >= 1, got 'two'"),
    "negative seed": (record(POLICY, "--seed", "-1"), 2, "argument --seed: must be an integer >= 0, got -1"),
    "1-step time limit": (record(POLICY, "--max-steps", "1"), 2,
                          "argument --max-steps: must be an integer >= 2, got 1"),
    "bench negative seed": (lambda tmp: ["bench", "--out", str(tmp / "out"), "--seeds", "0", "-1"], 2,
                            "argument --seeds: must be an integer >= 0, got -1"),
    # synthesize
    "checkpoint config out of range": (  # draccus wraps SD2AILConfig's error
        synthesize_from_a_changed_copy("config.json", lambda text: json.dumps({**json.loads(text), "disc_lr": -1.0})),
        2, "error: disc_lr must be a finite number in (0, inf), got -1.0"),
    "corrupt summary": (synthesize_from_a_changed_copy("sd2ail_summary.json", lambda text: "{not json"), 2,
                        "sd2ail_summary.json is not valid JSON (Expecting property name enclosed in double quotes"),
    "push while offline": (synthesize("--push-to-hub"), 2,  # the tests run with HF_HUB_OFFLINE=1
                           "error: --push-to-hub test/synth: HF_HUB_OFFLINE is set, so nothing can be pushed"),
    "private without push": (synthesize("--private"), 2,
                             "error: --private is the visibility of the Hub repo: it needs --push-to-hub"),
    "tau nan": (synthesize("--tau", "nan"), 2, f"{TAU}nan"),
    "tau -5": (synthesize("--tau", "-5"), 2, f"{TAU}-5"),
    "tau 0": (synthesize("--tau", "0"), 2, f"{TAU}0"),
    "tau 1": (synthesize("--tau", "1"), 2, f"{TAU}1"),
    "zero samples": (lambda tmp: synthesize()(tmp) + ["--num-samples", "0"], 2,
                     "argument --num-samples: must be an integer >= 1, got 0"),
    # push
    "push a folder that is no dataset": (not_a_dataset, 2, "is not an SD2AIL pseudo-expert dataset (one written by "
                                                           "`lerobot-sd2ail synthesize` or --policy.pseudo_export)"),
}


@pytest.mark.parametrize("case", CLI_CASES)
def test_lerobot_sd2ail_bad_input(case: str, tmp_path: Path, capsys):
    make_argv, code, message = CLI_CASES[case]
    argv = make_argv(tmp_path)
    before = snapshot(tmp_path)
    try:
        status = main(argv)
    except SystemExit as e:  # argparse's own errors
        status = e.code
    err = capsys.readouterr().err
    assert status == code
    last_line = err.strip().splitlines()[-1]
    assert message in last_line and "error: " in last_line, err[-2000:]
    assert "Traceback" not in err
    assert snapshot(tmp_path) == before and not (tmp_path / "out").exists()


def foreign_dataset(root: Path, actions: list[np.ndarray]) -> Path:
    """A Hopper-v5 LeRobotDataset written by LeRobot alone: one episode per array of actions, zero observations."""
    features = {"observation.state": {"dtype": "float32", "shape": (11,), "names": None},
                "action": {"dtype": "float32", "shape": (3,), "names": None}}
    dataset = LeRobotDataset.create(REPO_ID, 125, features, root=root, use_videos=False)
    for episode in actions:
        for action in episode:
            dataset.add_frame({"observation.state": np.zeros(11, np.float32), "action": action.astype(np.float32),
                               "task": TASK})
        dataset.save_episode()
    dataset.finalize()
    return root


def strong_dataset(tmp: Path) -> list[str]:
    actions = np.zeros((4, 3))
    actions[2, 1] = -5.0
    root = foreign_dataset(tmp / "strong", [np.zeros((3, 3)), actions])
    return [f"--dataset.repo_id={REPO_ID}", f"--dataset.root={root}", "--dataset.episodes=[0,1]"]


def short_dataset(tmp: Path) -> list[str]:
    root = foreign_dataset(tmp / "short", [np.zeros((3, 3)), np.zeros((1, 3))])
    return [f"--dataset.repo_id={REPO_ID}", f"--dataset.root={root}", "--dataset.episodes=[1]"]


def demos(*extra: str) -> callable:
    return lambda tmp, demo_root: [f"--dataset.repo_id={DEMO_REPO_ID}", f"--dataset.root={demo_root}", *extra]


TRAIN_CASES = {
    "diffusion_steps 0": (demos("--policy.diffusion_steps=0"), "diffusion_steps must be an integer >= 1, got 0"),
    "warmup -1": (demos("--policy.warmup_steps=-1"), "warmup_steps must be an integer >= 0, got -1"),
    "polyak tau 1.5": (demos("--policy.polyak_tau=1.5"), "polyak_tau must be a finite number in (0, 1], got 1.5"),
    "unknown task": (demos("--env.task=Hopper-v99"), "unknown task 'Hopper-v99': not a registered Gymnasium "
                                                     "environment (try one of Hopper-v5, Walker2d-v5, HalfCheetah-v5, "
                                                     "Ant-v5)"),
    "env of other dims": (demos("--env.task=Walker2d-v5"),
                          f"dataset '{DEMO_REPO_ID}' has observation.state dim 11 but Walker2d-v5 expects dim 17"),
    "task contradicts": (demos("--policy.env_task=Walker2d-v5"),
                         "--policy.env_task=Walker2d-v5 (the command line, or the config.json of a --policy.path "
                         "checkpoint) contradicts --env.task=Hopper-v5"),
    "task kwargs contradict": (demos('--policy.env_task_kwargs={"terminate_when_unhealthy": false}'),
                               "--policy.env_task_kwargs={{'terminate_when_unhealthy': False}} (the command line, "
                               "or the config.json of a --policy.path checkpoint) contradicts --env.task_kwargs={{}}, "
                               "the env lerobot-train evaluates on: give both the same kwargs, or only "
                               "--env.task_kwargs"),
    "push while offline": (demos("--policy.repo_id=user/sd2ail-hopper", "--policy.push_to_hub=true"),
                           "--policy.repo_id=user/sd2ail-hopper pushes the model at the end of training: "
                           "HF_HUB_OFFLINE is set, so nothing can be pushed"),
    "no update after warm-up": (demos("--steps=40"), "--steps=40 gives 40 env steps, not more than the 50 random "
                                                     "warm-up steps: at most one update would happen (lower "
                                                     "--policy.warmup_steps)"),
    "episode out of range": (demos("--dataset.episodes=[99]"), "--dataset.episodes: episode 99 does not exist: {demos} "
                                                               "has 4 episodes (0-3)"),
    "no episode": (demos("--dataset.episodes=[]"), "--dataset.episodes=[] selects no episode of {demos} (4 episodes, "
                                                   "0-3)"),
    "missing root": (lambda tmp, _: [f"--dataset.repo_id={REPO_ID}", f"--dataset.root={tmp / 'absent'}"],
                     "no LeRobotDataset at --dataset.root={tmp}/absent: {tmp}/absent/meta/info.json does not exist, "
                     f"and HF_HUB_OFFLINE is set, so lerobot cannot download {REPO_ID}"),
    "actions 5x out of bounds": (lambda tmp, _: strong_dataset(tmp),
                                 "action has 1 frames outside the Hopper-v5 action bounds, the worst at frame 2 of "
                                 "episode 1: action[1] = -5, bounds [-1, 1]"),
    "1-frame episode": (lambda tmp, _: short_dataset(tmp),
                        "episode 1 has 1 frame; expert episodes need at least 2 (1 episode shorter)"),
}


def assert_one_line_error(result: subprocess.CompletedProcess, message: str) -> None:
    assert result.returncode == 1, (result.stdout + result.stderr)[-3000:]
    assert "Traceback" not in result.stderr and "Couldn't instantiate" not in result.stderr, result.stderr[-3000:]
    assert result.stderr.strip().splitlines()[-1] == f"error: {message}", result.stderr[-3000:]


@pytest.mark.slow
@pytest.mark.parametrize("case", TRAIN_CASES)
def test_lerobot_train_bad_input(case: str, hopper_demos: Path, tmp_path: Path):
    make_args, message = TRAIN_CASES[case]
    args = [*TINY, "--steps=100", *make_args(tmp_path, hopper_demos), f"--output_dir={tmp_path / 'run'}"]
    before = snapshot(tmp_path, hopper_demos)
    result = subprocess.run([str(BIN / "lerobot-train"), *args], env=ENV, capture_output=True, text=True, timeout=600)
    assert_one_line_error(result, message.format(demos=hopper_demos, tmp=tmp_path))
    assert snapshot(tmp_path, hopper_demos) == before and not (tmp_path / "run").exists()


OSMESA_DRAWS = ("import os; os.environ['MUJOCO_GL'] = 'osmesa'\n"
                "from lerobot_sd2ail.envs import make_lerobot_env\n"
                "env = make_lerobot_env('Hopper-v5', None, 1, 8, 8); env.reset(seed=0); env.render()")


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["bogus", "osmesa"])
def test_an_opengl_backend_that_cannot_draw_is_refused_before_the_first_update(hopper_demos: Path, tmp_path: Path,
                                                                               backend: str):
    """lerobot-train's evaluations draw frames: a MUJOCO_GL that MuJoCo does not know is refused as the env is
    parsed; one whose library is missing (OSMesa, where it is not installed) before the first update, not with a
    traceback at the first evaluation after eval_freq steps of training."""
    if backend == "osmesa" and subprocess.run([sys.executable, "-c", OSMESA_DRAWS], env=ENV, capture_output=True,
                                              timeout=300).returncode == 0:
        pytest.skip("OSMesa draws frames on this machine")
    args = [*[a for a in TINY if not a.startswith("--env.render_every")], *demos()(tmp_path, hopper_demos),
            "--steps=100", "--eval_freq=60", "--env.render_every=50", f"--output_dir={tmp_path / 'run'}"]
    result = subprocess.run([str(BIN / "lerobot-train"), *args], env={**ENV, "MUJOCO_GL": backend},
                            capture_output=True, text=True, timeout=600)
    if backend == "bogus":
        assert_one_line_error(result, "invalid value for environment variable MUJOCO_GL: bogus: set it to egl, "
                                      "osmesa or glfw, or unset it")
    else:
        assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-3000:]
        last = result.stderr.strip().splitlines()[-1]
        assert last.startswith("error: MuJoCo cannot draw the evaluation's frames with MUJOCO_GL=osmesa (") and (
            last.endswith("): install that backend, choose another (MUJOCO_GL=egl, osmesa or glfw), or pass "
                          "--env.render_every=0 (evaluations without video frames)")), last
    assert "Eval policy" not in result.stdout + result.stderr and not (tmp_path / "run" / "checkpoints").exists()


def saved_config_with(tmp: Path, **values) -> Path:
    checkpoint = tmp / "checkpoint"
    shutil.copytree(EXPERTS / "hopper", checkpoint)
    config = json.loads((checkpoint / "config.json").read_text())
    (checkpoint / "config.json").write_text(json.dumps(config | values, indent=4))
    return checkpoint


EVAL_CASES = {
    "task of other dims": (lambda tmp: [f"--policy.path={EXPERTS / 'walker2d'}", "--env.task=Hopper-v5"],
                           f"the env Hopper-v5 does not match the sd2ail checkpoint {EXPERTS / 'walker2d'}: the "
                           "checkpoint was trained on Walker2d-v5 (observation.state dim 17, action dim 6), the env "
                           "Hopper-v5 has observation.state dim 11, action dim 3; evaluate it on "
                           "--env.task=Walker2d-v5"),
    "task of the same dims": (lambda tmp: [f"--policy.path={EXPERTS / 'walker2d'}", "--env.task=HalfCheetah-v5"],
                              f"the env HalfCheetah-v5 is not the task of the sd2ail checkpoint "
                              f"{EXPERTS / 'walker2d'}, which was trained on Walker2d-v5; evaluate it on "
                              "--env.task=Walker2d-v5"),
    "saved diffusion_steps -3": (lambda tmp: [f"--policy.path={saved_config_with(tmp, diffusion_steps=-3)}",
                                              "--env.task=Hopper-v5"],
                                 "diffusion_steps must be an integer >= 1, got -3"),
    "unknown task": (lambda tmp: [f"--policy.path={EXPERTS / 'hopper'}", "--env.task=Hopper-v99"],
                     "unknown task 'Hopper-v99': not a registered Gymnasium environment (try one of Hopper-v5, "
                     "Walker2d-v5, HalfCheetah-v5, Ant-v5)"),
    "negative render size": (lambda tmp: [f"--policy.path={EXPERTS / 'hopper'}", "--env.task=Hopper-v5",
                                          "--env.render_width=-4"], "--env.render_width must be >= 1, got -4"),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", EVAL_CASES)
def test_lerobot_eval_bad_input(case: str, tmp_path: Path):
    make_args, message = EVAL_CASES[case]
    args = [*make_args(tmp_path), "--env.type=mujoco", "--env.render_every=0", "--eval.n_episodes=1",
            "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={tmp_path / 'eval'}"]
    before = snapshot(tmp_path, EXPERTS)
    result = subprocess.run([str(BIN / "lerobot-eval"), *args], env=ENV, capture_output=True, text=True, timeout=600)
    assert_one_line_error(result, message)
    assert snapshot(tmp_path, EXPERTS) == before and not (tmp_path / "eval").exists()


@pytest.mark.slow
def test_errors_that_are_not_the_plugins_keep_their_traceback(hopper_demos: Path, tmp_path: Path):
    """The one-line display is only for the plugin's input errors: draccus's own parse error is printed as before."""
    args = [*TINY, *demos("--policy.diffusion_steps=ten")(tmp_path, hopper_demos), f"--output_dir={tmp_path / 'run'}"]
    result = subprocess.run([str(BIN / "lerobot-train"), *args], env=ENV, capture_output=True, text=True, timeout=600)
    assert result.returncode == 1 and "Traceback" in result.stderr
    assert "Couldn't parse 'ten' into an int" in result.stderr and "\nerror: " not in result.stderr


@pytest.mark.slow
@pytest.mark.parametrize("program, one_line", [("my_script.py", False), ("lerobot-train", True)])
def test_the_one_line_display_is_installed_in_lerobots_tools_only(tmp_path: Path, program: str, one_line: bool):
    """LeRobot's plugin loader imports the alias module into any process; only a lerobot-* program gets the hook, a
    user's own script keeps Python's traceback for the plugin's errors."""
    script = tmp_path / program
    script.write_text("import lerobot_policy_sd2ail\n"
                      "from lerobot_sd2ail.errors import ConfigError\n"
                      "raise ConfigError('a plugin error')\n")
    result = subprocess.run([sys.executable, str(script)], env=ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1
    assert (result.stderr == "error: a plugin error\n") == one_line, result.stderr[-2000:]
    assert ("Traceback" in result.stderr) != one_line
