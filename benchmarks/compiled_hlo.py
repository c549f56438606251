"""The sweep kernel's optimised HLO, normalised so that two checkouts can be compared line by line.

XLA:CPU runs exactly what this text says: where two checkouts print the same text, they run the same machine
code (the same speed and the same bits), whatever the Python around it looks like. Source locations, metadata
and instruction numbers are dropped; what is left is the operations, their shapes and the fusions::

    PYTHONPATH=. python benchmarks/compiled_hlo.py --p 5 > /tmp/a.txt
    (cd ../other-checkout && PYTHONPATH=. python benchmarks/compiled_hlo.py --p 5) > /tmp/b.txt
    diff /tmp/a.txt /tmp/b.txt && echo "the same compiled kernel"

The kernel is ``kernel.batch_metrics`` for one block of draws of a study like the default one (a, b, tau from
ranges, the regulator's bound p), compiled as the sweep engine compiles it.
"""

from __future__ import annotations

import argparse
import re
from functools import partial

import jax
import numpy as np

import jaxdelay as jd
from jaxdelay.loop import kernel
from jaxdelay.study.engine import Engine


def normalised_hlo(p: int, controller: str, draws: int, steps: int) -> list[str]:
    """The operations of the compiled sweep kernel, one per line, without names, numbers or metadata."""
    spec = jd.SweepSpec.from_dict(
        dict(
            seed=0,
            n_draws=draws,
            n_steps=steps,
            T=0.1,
            x0={"uniform": [-2.0, 2.0]},
            plant={"a": {"uniform": [0.0, 1.0]}, "b": {"uniform": [5.0, 20.0]}, "tau": {"uniform": [0.0, 0.1 * p]}},
            regulator={"p": p},
            controller=controller,
        )
    )
    engine = Engine(spec, draws, jax.local_devices()[:1])
    indices = np.arange(draws)
    columns = {name: np.asarray(column) for name, column in spec.sample(indices).items()}
    inputs = engine.inputs(columns, indices, engine.scenario)
    run = jax.jit(
        partial(
            kernel.batch_metrics,
            n_steps=steps,
            history_length=engine.history_length,
            settings=engine.settings,
            scenario=engine.scenario,
        )
    )
    text = run.lower(*inputs).compile().as_text()
    lines = []
    for line in text.splitlines():
        operation = re.match(r"^\s*(ROOT\s+)?[%\w.\-]+ = ", line)
        computation = re.match(r"^(ENTRY )?%?[\w.\-]+ .*\{$", line.strip())
        if operation or computation:
            line = re.sub(r", metadata=\{[^}]*\}", "", line)
            line = re.sub(r"stack_frame_id=\d+", "", line)
            lines.append(re.sub(r"\.\d+\b", "", line).strip())
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--p", type=int, default=5, help="the regulator's delay bound p")
    parser.add_argument("--controller", default="paper", help="any name a spec's controller takes")
    parser.add_argument("--draws", type=int, default=64, help="draws in the block (the sweep's block is 64)")
    parser.add_argument("--steps", type=int, default=200, help="horizon n_steps")
    args = parser.parse_args()
    print("\n".join(normalised_hlo(args.p, args.controller, args.draws, args.steps)))


if __name__ == "__main__":
    main()
