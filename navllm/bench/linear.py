"""Linear-layer throughput: `python -m navllm.bench linear [--seconds 1.0]`.

Times a linear layer's forward and backward (y = x W^T + b, then the input's and the weight's
gradients) at the shapes NavLLM's fine-tuning and evaluation use, one torch thread, through
PyTorch's own `F.linear` (MKL on the CPU) and through navllm.models.onednn_linear, alternated
per shape, and prints ONE JSON line: per shape, GFLOP/s of both and their ratio (oneDNN over
MKL), and `max_abs_diff` between the two outputs (they add in another order).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

# (rows, in, out): the fine-tuning batch (6 prompts of ~281 positions) through the LLM's
# attention and MLP, the Q-Former's 6 x 32 queries, and a few hundred rows into a wider layer
SHAPES = ((1686, 128, 128), (1686, 128, 256), (1686, 256, 128), (192, 128, 128), (512, 128, 384))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m navllm.bench linear", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="timing per shape and side")
    args = ap.parse_args(argv)
    import torch
    from torch.nn import functional as F

    from navllm.models import onednn_linear

    if not onednn_linear.available():
        print("this PyTorch build has no oneDNN: nothing to compare", file=sys.stderr)
        return 1
    torch.set_num_threads(1)
    torch.manual_seed(0)

    def rate(fn, flops: float) -> float:
        for _ in range(10):
            fn()
        start, n = time.perf_counter(), 0
        while time.perf_counter() - start < args.seconds:
            fn()
            n += 1
        return n * flops / (time.perf_counter() - start) / 1e9

    results = []
    for rows, d_in, d_out in SHAPES:
        x = torch.randn(rows, d_in, requires_grad=True)
        w = torch.randn(d_out, d_in, requires_grad=True)
        b = torch.randn(d_out, requires_grad=True)
        grad = torch.randn(rows, d_out)

        def step(fn):
            fn(x, w, b).backward(grad)

        flops = 3 * 2 * rows * d_in * d_out  # forward, input gradient, weight gradient
        mkl, onednn = rate(lambda: step(F.linear), flops), rate(lambda: step(onednn_linear.linear), flops)
        with torch.no_grad():
            diff = (F.linear(x, w, b) - onednn_linear.linear(x, w, b)).abs().max().item()
        results.append({"rows": rows, "in": d_in, "out": d_out, "mkl_gflops": round(mkl, 1),
                        "onednn_gflops": round(onednn, 1), "ratio": round(onednn / mkl, 3),
                        "max_abs_diff": diff})
    print(json.dumps({"bench": "linear", "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                      "shapes": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
