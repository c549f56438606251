"""Where one step of the sweep kernel spends its time: XLA:CPU's thunks (fusions, copies) per scan step.

Runs the metrics kernel of ``run_sweep`` on one device for one block of draws
(``jaxdelay.loop.batching.BLOCK``), records a
JAX profiler trace of one call and prints, for every thunk that runs once per step, its time per step,
with the shape it writes. The trace adds a fixed cost to every thunk (about 0.5 us here, visible on a
scalar ``wrapped_add``), so the small entries are mostly that cost; the large ones are the real work.

With jaxdelay's XLA setting (``jaxdelay._xla``) the whole scan is compiled into one function, which the
profiler sees as one event; this script therefore runs with XLA's defaults (``JAXDELAY_XLA_DEFAULTS=1``),
where every fusion of the step is its own thunk. The fusions are the same in both: the one function runs
them as consecutive loops, without the per-thunk dispatch.

    python benchmarks/profile_step.py --p 5
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import os
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

os.environ["JAXDELAY_XLA_DEFAULTS"] = "1"  # one thunk per fusion, so the trace shows them (see above)
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--p", type=int, default=5)
    parser.add_argument(
        "--batch",
        type=int,
        default=64,
        help="draws in the kernel call (one device); more than one block multiplies every thunk's count",
    )
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--top", type=int, default=25)
    args = parser.parse_args(argv)

    import jax

    import jaxdelay as jd
    from jaxdelay.loop.batching import BLOCK
    from jaxdelay.study.engine import Engine

    import _baselines as B

    jd.use_cpu_devices(1)
    spec = B.make_spec(args.p, args.batch, args.steps)
    engine = Engine(spec, args.batch, jax.local_devices()[:1])
    _, inputs = engine.draws(np.arange(args.batch))
    jax.block_until_ready(engine.metrics(*inputs))  # compile outside the trace
    shapes = _thunk_shapes(engine.metrics.lower(*inputs).compile().as_text())
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        jax.block_until_ready(engine.metrics(*inputs))
        jax.profiler.stop_trace()
        trace = json.load(gzip.open(next(Path(tmp).rglob("*.trace.json.gz"))))
    total, count = collections.Counter(), collections.Counter()
    for event in trace["traceEvents"]:
        if event.get("ph") == "X":
            total[event["name"]] += event["dur"]
            count[event["name"]] += 1
    calls = args.steps * -(-args.batch // BLOCK)  # each block runs the scan
    per_step = {name: t / args.steps for name, t in total.items() if count[name] == calls}
    print(
        f"p = {args.p} (n = {args.p + 3}), {args.batch} draws, {args.steps} steps, one device: "
        f"{len(per_step)} thunks per step, {sum(per_step.values()):.1f} us per step in them (traced)"
    )
    for name, us in sorted(per_step.items(), key=lambda item: -item[1])[: args.top]:
        print(f"  {us:7.2f} us  {name:40s} {shapes.get(name, '')}")
    return 0


def _thunk_shapes(hlo: str) -> dict[str, str]:
    """The shape each instruction of the optimized HLO writes, by name."""
    return {m.group(1): m.group(2) for m in re.finditer(r"^\s*%?([\w.-]+) = (\S+?\[[^\]]*\])", hlo, re.M)}


if __name__ == "__main__":
    raise SystemExit(main())
