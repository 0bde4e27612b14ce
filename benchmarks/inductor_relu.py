"""Why ``joint_fused`` has its own ReLU: inductor's bool-mask store against eager's ReLU.

Where a layer's weights take no gradient (the actor loss's pass through the detached
critics), AOTAutograd's partitioner saves ReLU's backward mask as a bool tensor, and
inductor's vectorised store of it is slow on this CPU. This times, on one ``[6, 64, 1024]``
activation (one hidden layer of every agent at batch 1024), CPU ms per call (the best of ``--calls``):

* ``eager_relu_ms``, ``compiled_relu_ms``: ``relu(x * c)``, eager and compiled;
* ``eager_relu_and_mask_ms``, ``compiled_relu_and_mask_ms``: the same plus ``y <= 0`` as a
  bool tensor, the pattern the partitioner emits; ``mask_store_over_relu`` is the compiled
  one over eager's ReLU.

    python benchmarks/inductor_relu.py [--shape 6 64 1024] [--calls 50] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def _relu(x: torch.Tensor) -> torch.Tensor:
    return torch.relu(x * 1.0001)


def _relu_and_mask(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    y = torch.relu(x * 1.0001)
    return y, y <= 0


def _cpu_ms(fn, x: torch.Tensor, calls: int) -> float:
    for _ in range(3):
        fn(x)
    times = []
    for _ in range(calls):
        start = time.process_time()
        fn(x)
        times.append(time.process_time() - start)
    return min(times) * 1e3


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", type=int, nargs="+", default=[6, 64, 1024])
    parser.add_argument("--calls", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="(the output is always JSON)")
    args = parser.parse_args(argv)
    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    x = torch.randn(*args.shape)
    result = {
        "shape": args.shape,
        "threads": args.threads,
        "torch": torch.__version__,
        "eager_relu_ms": _cpu_ms(_relu, x, args.calls),
        "compiled_relu_ms": _cpu_ms(torch.compile(_relu), x, args.calls),
        "eager_relu_and_mask_ms": _cpu_ms(_relu_and_mask, x, args.calls),
        "compiled_relu_and_mask_ms": _cpu_ms(torch.compile(_relu_and_mask), x, args.calls),
    }
    result = {k: round(v, 3) if isinstance(v, float) else v for k, v in result.items()}
    result["mask_store_over_relu"] = round(
        result["compiled_relu_and_mask_ms"] / result["eager_relu_ms"], 1
    )
    torch.set_num_threads(threads)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
