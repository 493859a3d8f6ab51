"""Helpers of the scripts in benchmarks/: the quick start's kept logs, the throughput benchmark's FLOP floor."""

import json
import re
from pathlib import Path

import pytest
import torch

from lerobot_sd2ail.bench_report import parse_log

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def scripts(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))


def test_flops_are_counted_by_the_dtype_that_runs_them_and_each_dtype_meets_its_own_rate(scripts):
    """A float32 and a bfloat16 matmul, forward and backward: 2mkn per product, summed under the output's dtype; the
    floor is each dtype's FLOPs at its own rate."""
    from bench_throughput import DtypeFlopCounter, floor_seconds

    m, k, n = 8, 16, 4
    a = torch.randn(m, k, requires_grad=True)
    b = torch.randn(k, n)
    counter = DtypeFlopCounter()
    with counter:
        (a @ b).sum().backward()  # forward, and the gradient of a: 2 products in float32
        a.detach().bfloat16() @ b.bfloat16()  # 1 product in bfloat16
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            a @ b  # 1 more: float32 tensors, run in bfloat16 by autocast (the no-grad diffusion passes)
    assert dict(counter.by_dtype) == {"float32": 2 * (2 * m * k * n), "bfloat16": 2 * (2 * m * k * n)}
    assert floor_seconds({"float32": 4e9, "bfloat16": 6e9}, {"float32": 2.0, "bfloat16": 3.0}) == pytest.approx(4.0)


def test_the_kept_quick_start_logs_hold_the_returns_of_its_json(scripts):
    """benchmarks/quick_start.py keeps each progress bar's last state; the kept logs parse to the JSON's returns."""
    from quick_start import compact

    log = "a\nTraining:   0%|  | 0/9\nTraining:  50%|# | 5/9\nINFO x\nRollout:  9%|\nTraining: 100%|##| 9/9\rdone\nb"
    assert compact(log) == "a\nTraining:  50%|# | 5/9\nINFO x\nRollout:  9%|\ndone\nb"
    kept = BENCHMARKS / "results" / "quick_start"
    record = json.loads((kept / "quick_start.json").read_text())
    evals, _ = parse_log((kept / "train.log").read_text())
    assert [(e["step"], e["return"]) for e in evals] == [(e["step"], e["return"]) for e in record["train"]["evals"]]
    assert f"'avg_sum_reward': {record['eval']['return']!r}" in (kept / "eval.log").read_text()
    for log in ("train.log", "eval.log"):
        assert not re.search(r"/(?:work|tmp|home|root|Users|mnt|var)/", (kept / log).read_text()), log  # no local path
