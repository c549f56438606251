"""What jaxdelay's XLA:CPU setting (``jaxdelay._xla``) and the block size (``jaxdelay.loop.batching.BLOCK``) are worth.

Times the sweep's metrics kernel on one device (the call ``run_sweep`` makes, without its host work) in a
fresh process per configuration, because XLA reads its flags once per process:

* ``xla-defaults, block 256``: ``JAXDELAY_XLA_DEFAULTS=1``, XLA's own settings (a while loop runs as
  thunks, one per fusion), in blocks of 256 draws: the kernel as it ran before ``jaxdelay._xla``
  (256 draws per call was then the default chunk at p = 5);
* ``jaxdelay``: what ``import jaxdelay`` sets (the scan compiled into one function), blocks of 64;
* ``jaxdelay, block 32 / 128 / 256``: the same with other block sizes;
* ``jaxdelay + 512-bit``: plus ``--xla_cpu_prefer_vector_width=512`` (AVX-512), which jaxdelay does not
  set because results then depend on a draw's lane (tests/test_kernel.py,
  ``test_a_draws_result_does_not_depend_on_its_lane``).

Rounds are interleaved (every configuration once, then again); the median over rounds is printed, with
the ratio to the first configuration. The machine is shared: quote the ratios.

    python benchmarks/xla_settings.py                 # p 5 10 20, 1024 draws, 5 rounds: about 6 minutes
    python benchmarks/xla_settings.py --p 5 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

CONFIGS = {  # name -> (environment, block; None: jaxdelay.loop.batching.BLOCK)
    "xla-defaults, block 256": ({"JAXDELAY_XLA_DEFAULTS": "1"}, 256),
    "jaxdelay": ({}, None),
    "jaxdelay, block 32": ({}, 32),
    "jaxdelay, block 128": ({}, 128),
    "jaxdelay, block 256": ({}, 256),
    "jaxdelay + 512-bit": ({"XLA_FLAGS": "--xla_cpu_prefer_vector_width=512"}, None),
}
BASELINE = next(iter(CONFIGS))


def child(p: int, draws: int, steps: int, calls: int, block: int | None) -> dict:
    """In this (fresh) process: draw-steps per second of the metrics kernel, median of ``calls`` calls."""
    import time

    import jax

    import jaxdelay as jd
    from jaxdelay.loop import batching
    from jaxdelay.study.engine import Engine

    import _baselines as B

    if block is not None:
        batching.BLOCK = block  # read when the kernel is traced, below
    jd.use_cpu_devices(1)
    spec = B.make_spec(p, draws, steps)
    engine = Engine(spec, draws, jax.local_devices()[:1])
    _, inputs = engine.draws(np.arange(draws))
    start = time.perf_counter()
    jax.block_until_ready(engine.metrics(*inputs))
    first = time.perf_counter() - start
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        jax.block_until_ready(engine.metrics(*inputs))
        times.append(time.perf_counter() - start)
    return {"rate": draws * steps / float(np.median(times)), "first_call_s": first}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--p", type=int, nargs="+", default=[5, 10, 20])
    parser.add_argument("--draws", type=int, default=1024, help="draws in the kernel call (one device)")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--calls", type=int, default=5, help="timed calls per process after the first")
    parser.add_argument("--rounds", type=int, default=5, help="fresh processes per configuration, interleaved")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        config = json.loads(args.child)
        print(json.dumps(child(**config)))
        return 0

    env_base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXDELAY_XLA_DEFAULTS")}
    print(
        f"metrics kernel, one device, {args.draws} draws x {args.steps} steps; draw-steps/s per device, "
        f"median of {args.rounds} fresh processes x {args.calls} calls (ratio to {BASELINE})"
    )
    for p in args.p:
        rates = {name: [] for name in CONFIGS}
        first = {name: [] for name in CONFIGS}
        for _ in range(args.rounds):
            for name, (env, block) in CONFIGS.items():
                config = {"p": p, "draws": args.draws, "steps": args.steps, "calls": args.calls, "block": block}
                run = subprocess.run(
                    [sys.executable, __file__, "--child", json.dumps(config)],
                    cwd=HERE,
                    env={**env_base, **env},
                    capture_output=True,
                    text=True,
                    check=True,
                )
                result = json.loads(run.stdout.strip().splitlines()[-1])
                rates[name].append(result["rate"])
                first[name].append(result["first_call_s"])
        base = np.median(rates[BASELINE])
        print(f"p = {p}")
        for name in CONFIGS:
            rate = np.median(rates[name])
            print(
                f"  {name:26s} {rate:10.3g}  {rate / base:5.2f}x   first call (compile + run) "
                f"{np.median(first[name]):.2f} s"
            )
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    raise SystemExit(main())
