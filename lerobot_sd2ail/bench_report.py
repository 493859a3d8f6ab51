"""The bench's outputs: results.json (every evaluation and logged metric of every run), table.md, PNG plots."""

from __future__ import annotations

import contextlib
import fcntl
import importlib.util
import json
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lerobot_sd2ail import analysis
from lerobot_sd2ail.atomic_files import write_atomic
from lerobot_sd2ail.bench import LOG_FILE, Bench, Run, portable, relative
from lerobot_sd2ail.bench_inputs import RESULTS_FILE, TASKS, BenchError, load_archive

TABLE = "table.md"
REPORT_LOCK = ".report.lock"  # held while results.json is read and written
ANALYSIS_KEYS = ("fd_pseudo_real", "fd_random_real", "reward_env_corr",  # the paper's analyses
                 "d_real", "d_agent", "d_pseudo", "tau", "pseudo_admission_rate")  # discriminator diagnostics

_EVAL = re.compile(r"Eval policy at step (\d+)")
_EPISODES = re.compile(r"Suite per_task aggregated: .*?'sum_rewards': \[([^\]]*)\]")
_OVERALL = re.compile(r"Suite overall aggregated: \{'avg_sum_reward': ([^,]+),.*?'n_episodes': (\d+)")
_METRICS = re.compile(r"(?:^|\s)sd2ail ((?:\w+=\S+ ?)+)")
_FRESH = re.compile(r"=== bench fresh ")  # anywhere: a killed run's log can end inside a progress-bar line


def _finite(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _aligned(series: Sequence[list[dict]], x: str, y: str) -> tuple[list[int], np.ndarray]:
    """(x values common to every series, array (series, len(x)) of y there); only series that have `y`."""
    series = [[p for p in s if p.get(y) is not None] for s in series]
    series = [s for s in series if s]
    if not series:
        return [], np.zeros((0, 0))
    common = sorted(set.intersection(*({p[x] for p in s} for s in series)))
    return common, np.array([[next(p[y] for p in s if p[x] == c) for c in common] for s in series])


def _numbers(values: dict[str, str]) -> dict[str, float]:
    """The logged `key=value` pairs whose value is a number, as floats."""
    numbers = {}
    for key, value in values.items():
        with contextlib.suppress(ValueError):
            numbers[key] = float(value)
    return numbers


def _reported(runs: list[dict]) -> list[dict]:
    """The seeds a row reports: the finished ones, or all of them (an interim view) while none has finished.

    A run still in progress would otherwise cut every finished seed's curve at its last evaluation."""
    return [r for r in runs if r["status"] == "done"] or runs


def parse_log(text: str) -> tuple[list[dict], list[dict]]:
    """(evaluations, analysis metrics) in a lerobot-train log; a step seen again (after a resume) keeps its last value.

    Evaluations: {"step", "return" (lerobot's avg_sum_reward), "n_episodes", "episode_returns"} from lerobot-train's
    "Eval policy at step N" / "Suite ... aggregated" lines; metrics: {"env_steps", every numeric key} of the
    policy's `sd2ail k=v` lines (the analysis keys, the losses, alpha, eta, ...), or {"updates", ...} for the BC row,
    which steps no env.
    """
    evals: dict[int, dict] = {}
    metrics: dict[int, dict] = {}
    step, episodes = None, []
    for line in re.split(r"[\r\n]+", text):
        if m := _EVAL.search(line):
            step, episodes = int(m.group(1)), []
        elif (m := _EPISODES.search(line)) and step is not None:
            episodes = [float(v) for v in m.group(1).split(",") if v.strip()]
        elif (m := _OVERALL.search(line)) and step is not None:
            evals[step] = {"step": step, "return": float(m.group(1)), "n_episodes": int(m.group(2)),
                           "episode_returns": episodes}
            step = None
        elif m := _METRICS.search(line):
            values = dict(pair.split("=", 1) for pair in m.group(1).split())
            clock = "env_steps" if "env_steps" in values else "updates" if "updates" in values else None
            if clock is not None:
                at = int(float(values.pop(clock)))
                metrics[at] = {clock: at, **_numbers(values)}
    return [evals[s] for s in sorted(evals)], [metrics[s] for s in sorted(metrics)]


def split_attempts(text: str) -> list[str]:
    """A run's log cut where the bench started the run from scratch: one piece per attempt (a resume stays in the
    piece of the attempt it resumes)."""
    starts = [m.start() for m in _FRESH.finditer(text)][1:]
    return [text[a:b] for a, b in zip([0, *starts], [*starts, len(text)], strict=True)]


def _attempt_data(text: str) -> tuple[list[dict], list[dict]]:
    """(evaluations, analysis metrics) of one attempt's log, non-finite values as None."""
    evals, metrics = parse_log(text)
    evals = [{**e, "return": _finite(e["return"]), "episode_returns": [_finite(r) for r in e["episode_returns"]]}
             for e in evals]
    return evals, [{k: _finite(v) if k not in ("env_steps", "updates") else v for k, v in m.items()} for m in metrics]


def _launch_groups(launches: list[dict] | None, attempts: int) -> list[list[dict] | None]:
    """The launches of each attempt (each starts with a fresh launch); all of them the last one's if they do not
    split into `attempts` groups."""
    groups: list[list[dict]] = []
    for launch in launches or []:
        if launch["state"] == "fresh" or not groups:
            groups.append([])
        groups[-1].append(launch)
    if launches is None or len(groups) != attempts:
        return [None] * (attempts - 1) + [launches]
    return list(groups)


def run_results(bench: Bench, run: Run) -> dict:
    """One run's record: its identity, arguments, launches (None if none was recorded), status, every
    evaluation and analysis metric, and missing evaluations; read from its folder, or kept from the last results.json
    if nothing of the folder is left. An attempt started again from scratch (its checkpoint gone) is kept, with its
    evaluations and metrics, in `earlier_attempts`."""
    if (archived := bench.archived(run)) is not None:
        return archived
    folder = bench.run_dir(run)
    record = bench.record(run)
    bench.check_record(run, record)  # a report of runs made with other arguments would label them with these
    log = folder / LOG_FILE
    pieces = split_attempts(log.read_text(errors="replace")) if log.is_file() else [""]
    launches = _launch_groups(_launches(record), len(pieces))
    data = [_attempt_data(piece) for piece in pieces]
    earlier = [*record.get("earlier_attempts", []),
               *({"launches": group, "status": "started again", "evals": evals, "analysis": metrics}
                 for group, (evals, metrics) in zip(launches[:-1], data[:-1], strict=True))]
    evals, metrics = data[-1]
    status = record.get("status", "not started")
    steps, eval_freq = bench.schedule(run)
    got = {e["step"] for e in evals}
    missing = [s for s in range(eval_freq, steps + 1, eval_freq) if s not in got] if status == "done" else []
    return {"key": run.key, "task": run.task, "env": TASKS[run.task], "trajectories": run.trajectories,
            "variant": run.variant, "label": run.label, "diffusion_steps": run.diffusion_steps, "seed": run.seed,
            "args": portable(record["argv"]) if "argv" in record else None, "inputs": record.get("inputs"),
            "launches": launches[-1],
            "status": status, "steps": steps, "eval_freq": eval_freq, "evals": evals, "missing_evals": missing,
            "analysis": metrics, "log": relative(log, bench.out)} | ({"earlier_attempts": earlier} if earlier else {})


def summarise(runs: list[dict], expert_return: float) -> dict:
    """Both protocols (and as fractions of the expert return) and the final analysis metrics of one group of seeds,
    over its reported seeds (`_reported`)."""
    reported = _reported(runs)
    steps, curves = _aligned([r["evals"] for r in reported], "step", "return")
    row = {"seeds": len(runs), "done": sum(r["status"] == "done" for r in runs), "reported_seeds": len(curves),
           "last_step": steps[-1] if steps else None, "evaluations": len(steps)}
    if steps:
        (paper, paper_std), (final, final_std) = analysis.paper_protocol(curves), analysis.final_protocol(curves)
        row.update(paper=paper, paper_std=paper_std, paper_fraction=_finite(analysis.fraction(paper, expert_return)),
                   final=final, final_std=final_std, final_fraction=_finite(analysis.fraction(final, expert_return)))
    for key in ANALYSIS_KEYS:  # each seed's mean over its last 5 logged values, then the mean over seeds
        finals = [np.mean(v[-analysis.FINAL_EVALS:]) for r in reported
                  if (v := [m[key] for m in r["analysis"] if m.get(key) is not None])]
        row[key] = float(np.mean(finals)) if finals else None
    return row


def collect(bench: Bench) -> dict:
    """Everything the report shows, as one JSON-able dict."""
    planned = {run.key: run_results(bench, run) for run in bench.runs}  # runs outside the plan keep their records
    runs = [planned.pop(key, record) for key, record in bench.archive.runs.items()] + list(planned.values())
    tasks = {**bench.archive.tasks, **{t: {"env": TASKS[t], "dataset": relative(e.root), "episodes": e.episodes,
                                           "episode_returns": e.returns, "expert_return": e.mean_return}
                                       for t, e in bench.experts.items()}}
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault((r["task"], r["trajectories"], r["label"]), []).append(r)
    table = [{"task": task, "env": TASKS[task], "trajectories": n, "variant": label,
              "expert_return": tasks[task]["expert_return"], **summarise(group, tasks[task]["expert_return"])}
             for (task, n, label), group in groups.items()]
    return {"tasks": tasks, "runs": runs, "table": table,
            "protocols": {"paper": f"max over evaluations of the seed mean of {analysis.SMOOTH_WINDOW}-point "
                                   "smoothed (edge-padded) curves; ± seed std there",
                          "final": f"seed mean of each seed's mean of its last {analysis.FINAL_EVALS} evaluations; "
                                   "± seed std"}}


def _cell(value: float | None, std: float | None = None, fmt: str = ".1f") -> str:
    if value is None:
        return "–"
    return f"{value:{fmt}} ± {std:{fmt}}" if std is not None else f"{value:{fmt}}"


def markdown_table(results: dict) -> str:
    """table.md: both protocols with their fractions of the expert return, and the analysis metrics."""
    lines = ["# SD2AIL benchmark", "",
             f"- Paper protocol: {results['protocols']['paper']}.",
             f"- Final return: {results['protocols']['final']}.",
             ("- × expert: the value divided by the expert return, the mean return of all episodes of the task's "
              "expert dataset (meta/sd2ail.json)."),
             ("- Each row reports its finished seeds (a row with none finished shows its seeds in progress, as an "
              "interim view); they are aligned on the evaluation steps they all have; *last step* is the last of "
              "those. ± is the population std over seeds (ddof 0, as the reference's np.std); none for one seed."),
             ("- FD: Fréchet distance to the real expert (s, a) (model space: observations normalised by the expert "
              "statistics, actions in [-1, 1]) of the pseudo-expert buffer and of the random warm-up transitions; "
              "corr: Pearson correlation of the surrogate and the env reward on the agent batch of an update. Each "
              "seed's mean over its last 5 logged values, then the mean over seeds."), "",
             ("| task | trajectories | variant | seeds reported / done / planned | last step | paper protocol "
              "| × expert | final return | × expert | FD pseudo–real | FD random–real | reward–env corr |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in results["table"]:
        spread = row["reported_seeds"] > 1
        lines.append(
            f"| {row['env']} | {row['trajectories']} | {row['variant']} "
            f"| {row['reported_seeds']} / {row['done']} / {row['seeds']} "
            f"| {row['last_step'] if row['last_step'] is not None else '–'} "
            f"| {_cell(row.get('paper'), row.get('paper_std') if spread else None)} "
            f"| {_cell(row.get('paper_fraction'), fmt='.3f')} "
            f"| {_cell(row.get('final'), row.get('final_std') if spread else None)} "
            f"| {_cell(row.get('final_fraction'), fmt='.3f')} "
            f"| {_cell(row['fd_pseudo_real'], fmt='.2f')} | {_cell(row['fd_random_real'], fmt='.2f')} "
            f"| {_cell(row['reward_env_corr'], fmt='.3f')} |")
    lines += ["", "## Discriminator diagnostics", "",
              ("Training-time D (one random diffusion step per sample) of the real-expert, agent and pseudo-expert "
               "batches of an update, τ (mean all-T D of the real batch) and the share of generated candidates "
               "admitted (D > τ); each seed's mean over its last 5 logged values, then the mean over seeds."), "",
              "| task | trajectories | variant | D real | D agent | D pseudo | τ | admission rate |",
              "|---|---|---|---|---|---|---|---|"]
    for row in results["table"]:
        cells = " | ".join(_cell(row[k], fmt=".3f") for k in ("d_real", "d_agent", "d_pseudo", "tau"))
        lines.append(f"| {row['env']} | {row['trajectories']} | {row['variant']} | {cells} "
                     f"| {_cell(row['pseudo_admission_rate'], fmt='.4f')} |")
    experts = [f"{t['env']} {t['expert_return']:.1f} ({t['episodes']} episodes)" for t in results["tasks"].values()]
    return "\n".join([*lines, "", f"Expert returns: {', '.join(experts)}.", ""])


def _band(ax, x: list[int], values: np.ndarray, label: str, **style) -> None:
    mean, std = values.mean(axis=0), values.std(axis=0)
    seeds = values.shape[0]
    (line,) = ax.plot(x, mean, label=f"{label} ({seeds} seed{'s' if seeds > 1 else ''})", **style)
    ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)


def require_matplotlib() -> None:
    """The report's plots need matplotlib (the `bench` extra)."""
    if importlib.util.find_spec("matplotlib") is None:
        raise BenchError("the bench plots need matplotlib: pip install 'lerobot_policy_sd2ail[bench]'")


def plot_group(out: Path, task: str, n: int, runs: list[dict], expert_return: float) -> list[Path]:
    """curves_<task>_traj<n>.png (mean ± std over seeds, expert line) and analysis_<task>_traj<n>.png."""
    require_matplotlib()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(dict.fromkeys(r["label"] for r in runs))
    by_label = {label: _reported([r for r in runs if r["label"] == label]) for label in labels}
    title = f"{TASKS[task]}, {n} expert trajector{'y' if n == 1 else 'ies'}"
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, group in by_label.items():
        steps, curves = _aligned([r["evals"] for r in group], "step", "return")
        if steps:
            _band(ax, steps, curves, label, marker="o", markersize=3)
    ax.axhline(expert_return, color="black", linestyle="--", label=f"expert ({expert_return:.1f})")
    ax.set(title=title, xlabel="lerobot-train step (= env step; BC: gradient step)", ylabel="evaluation return")
    _legend(ax, 8)
    paths = [out / f"curves_{task}_traj{n}.png"]
    fig.tight_layout()
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)
    fig, (ax_fd, ax_corr) = plt.subplots(1, 2, figsize=(11, 4.5))
    drawn = False
    for label, group in by_label.items():
        series = [r["analysis"] for r in group]
        for ax, key in ((ax_fd, "fd_pseudo_real"), (ax_corr, "reward_env_corr")):
            x, values = _aligned(series, "env_steps", key)
            if x:
                _band(ax, x, values, label)
                drawn = True
        x, values = _aligned(series, "env_steps", "fd_random_real")
        if x:
            ax_fd.axhline(float(values.mean()), linestyle=":", color="gray", label=f"random warm-up ({label})")
    if not drawn:
        plt.close(fig)
        return paths
    ax_fd.set(title=f"{title}: FD to real experts", xlabel="env step", ylabel="Fréchet distance")
    ax_corr.set(title="surrogate vs env reward", xlabel="env step", ylabel="Pearson correlation")
    for ax in (ax_fd, ax_corr):
        _legend(ax, 7)
    paths.append(out / f"analysis_{task}_traj{n}.png")
    fig.tight_layout()
    fig.savefig(paths[1], dpi=120)
    plt.close(fig)
    return [*paths, plot_discriminator(out, title, task, n, by_label)]


def plot_discriminator(out: Path, title: str, task: str, n: int, by_label: dict[str, list[dict]]) -> Path:
    """discriminator_<task>_traj<n>.png: D on real / agent / pseudo batches and the admission rate over training."""
    import matplotlib.pyplot as plt

    fig, (ax_d, ax_rate) = plt.subplots(1, 2, figsize=(11, 4.5))
    for index, (label, group) in enumerate(by_label.items()):
        series = [r["analysis"] for r in group]
        for key, style in (("d_real", "-"), ("d_agent", "--"), ("d_pseudo", ":")):
            x, values = _aligned(series, "env_steps", key)
            if x:
                _band(ax_d, x, values, f"{label} {key[2:]}", color=f"C{index}", linestyle=style)
        x, values = _aligned(series, "env_steps", "pseudo_admission_rate")
        if x:
            _band(ax_rate, x, values, label, color=f"C{index}")
    ax_d.set(title=f"{title}: discriminator D", xlabel="env step", ylabel="training-time D", ylim=(0, 1))
    ax_rate.set(title="pseudo-expert admission (D > τ)", xlabel="env step", ylabel="share of candidates")
    for ax in (ax_d, ax_rate):
        _legend(ax, 7)
    path = out / f"discriminator_{task}_traj{n}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(bench: Bench) -> list[Path]:
    """Write results.json, table.md and the PNGs into the bench's output folder; return their paths. Another bench on
    the same folder may have written results.json since this one was planned: it is read again, under a lock, so the
    records of its runs stay."""
    bench.out.mkdir(parents=True, exist_ok=True)
    paths = [bench.out / RESULTS_FILE, bench.out / TABLE]
    lock = os.open(bench.out / REPORT_LOCK, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        bench.archive = load_archive(bench.out, bench.experts)
        results = collect(bench)
        write_atomic(paths[0], json.dumps(results, indent=1, allow_nan=False) + "\n")
        write_atomic(paths[1], markdown_table(results))
    finally:
        os.close(lock)
    groups: dict[tuple[str, int], list[dict]] = {}
    for r in results["runs"]:
        groups.setdefault((r["task"], r["trajectories"]), []).append(r)
    for (task, n), runs in groups.items():
        paths += plot_group(bench.out, task, n, runs, results["tasks"][task]["expert_return"])
    return paths


def _launches(record: dict) -> list[dict] | None:
    """Each start or resume of a run with its date and machine (run.json keeps the time of day; the report only
    the date, as every machine-dependent number in it)."""
    launches = record.get("launches")
    if launches is None:
        return None
    return [{"state": launch["state"], "date": launch["at"][:10], "machine": launch["machine"]} for launch in launches]


def _legend(ax, fontsize: int) -> None:
    """A legend where the axes drew a labelled series (DiffAIL has no admission rate, BC no reward correlation)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=fontsize)
