"""Matmul rates on one thread at the shapes an SD2AIL update runs (rows x 256 x 256): torch's float32 `addmm` (MKL on
x86), oneDNN's float32 linear (`torch.ops.mkldnn._linear_pointwise` on strided tensors) and bfloat16 `addmm`.

Prints a table and writes a JSON naming the machine and the command. Run it on a quiet machine.

usage: python benchmarks/bench_gemm.py [--out FILE] [--seconds 1.5]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from lerobot_sd2ail.bench import machine

ROWS = (256, 2304, 2560)  # a SAC batch; the discriminator's training batch; T x 256 rows of an all-T pass
WIDTH = 256


def rate(fn: Callable[[], torch.Tensor], flops: int, seconds: float) -> float:
    """GFLOP/s of `fn`, called back to back for `seconds` after five warm-up calls."""
    for _ in range(5):
        fn()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        calls += 1
    return flops * calls / (time.perf_counter() - start) / 1e9


def rates(rows: int, seconds: float) -> dict[str, float | None]:
    """The three kernels on x (rows x 256) times W^T (256 x 256) plus a bias."""
    x, w, b = torch.randn(rows, WIDTH), torch.randn(WIDTH, WIDTH), torch.randn(WIDTH)
    flops = 2 * rows * WIDTH * WIDTH
    out = {"float32_addmm": rate(lambda: torch.addmm(b, x, w.t()), flops, seconds)}
    onednn = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    out["float32_onednn_linear"] = (
        rate(lambda: torch.ops.mkldnn._linear_pointwise(x, w, b, "none", [], ""), flops, seconds) if onednn else None
    )
    xb, wb, bb = x.bfloat16(), w.bfloat16(), b.bfloat16()
    out["bfloat16_addmm"] = rate(lambda: torch.addmm(bb, xb, wb.t()), flops, seconds)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/throughput/gemm.json"))
    parser.add_argument("--seconds", type=float, default=1.5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    report = {
        "shape": f"rows x {WIDTH} x {WIDTH}, one thread",
        "gflops": {str(rows): rates(rows, args.seconds) for rows in ROWS},
        "command": " ".join(["python", *sys.argv]),
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"),
    }
    print(f"{report['machine']['cpu']} ({report['machine']['cpu_capability']}), torch {report['machine']['torch']}")
    print(f"{'rows':>6} {'float32 addmm':>14} {'float32 oneDNN':>15} {'bfloat16 addmm':>15}  GFLOP/s")
    for rows, r in report["gflops"].items():
        onednn = f"{r['float32_onednn_linear']:15.1f}" if r["float32_onednn_linear"] else f"{'-':>15}"
        print(f"{rows:>6} {r['float32_addmm']:14.1f} {onednn} {r['bfloat16_addmm']:15.1f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
