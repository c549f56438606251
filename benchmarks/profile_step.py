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

Then it splits the time per phase of the step (RLS (17)-(18), projection L, beta (13), eta (8) / eta_hat (9),
control (15), regressor (6), plant (5), metrics, V (24) with P^-1): each instruction of the optimized HLO
belongs to the innermost function of its source stack that is a phase (``PHASES``), and a thunk's time is
split over its instructions' phases in proportion to the elements each writes.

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
    hlo = engine.metrics.lower(*inputs).compile().as_text()
    shapes = _thunk_shapes(hlo)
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
    # "end: <thunk>" events mark an asynchronous thunk's completion, not work of their own.
    per_step = {
        name: t / args.steps for name, t in total.items() if count[name] == calls and not name.startswith("end: ")
    }
    print(
        f"p = {args.p} (n = {args.p + 3}), {args.batch} draws, {args.steps} steps, one device: "
        f"{len(per_step)} thunks per step, {sum(per_step.values()):.1f} us per step in them (traced)"
    )
    for name, us in sorted(per_step.items(), key=lambda item: -item[1])[: args.top]:
        print(f"  {us:7.2f} us  {name:40s} {shapes.get(name, '')}")
    moved = _thunk_bytes(hlo, shapes)
    per_draw = sum(moved.get(name, 0) for name in per_step) / args.batch
    print(f"bytes the per-step thunks read and write, per draw-step (optimized HLO): {per_draw:.0f}")
    phases = collections.Counter()
    for name, share in _thunk_phases(hlo).items():
        for phase, weight in share.items():
            phases[phase] += per_step.get(name, 0.0) * weight
    traced = sum(per_step.values())
    print("per phase of the step (a thunk's time split over its instructions' phases, by elements written):")
    for phase, us in phases.most_common():
        print(f"  {us:7.2f} us  {100 * us / traced:5.1f} %  {phase}")
    return 0


#: The phase of the step an instruction belongs to: the innermost function of its stack (its source) that is
#: one of these. Helpers used everywhere (ordered_dot, outer, _where, gather, ...) are looked through.
PHASES = {
    "rls_update": "RLS (17)-(18)",
    "_covariance_update": "RLS (17)-(18)",
    "project": "projection L (19)-(22)",
    "_project_paper": "projection L (19)-(22)",
    "betas": "beta (13)",
    "state_substitution": "eta (8), eta_hat (9)",
    "control": "control (15)",
    "regressor": "regressor zeta (6)",
    "lyapunov": "V (24) and P^-1",
    "_once": "V (24) and P^-1",
    "plant_step": "plant (5)",
    "update": "metrics",
    "_update_rates": "metrics",
    "finish": "metrics",
}
#: Lines of regulator_step (which calls the phases above) that are a phase's own: the hold of (17)-(18) for
#: k <= k0 and the P^-1 update of (18) inverted.
REGULATOR_STEP_LINES = {"P_inv": "V (24) and P^-1", "zeta_adapt": "V (24) and P^-1", "adapt": "RLS (17)-(18)"}


def _thunk_phases(hlo: str) -> dict[str, dict[str, float]]:
    """For each thunk of the optimized HLO, the share of each phase (``PHASES``) in the elements it writes."""
    sections = {}
    for title in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
        block = re.search(rf"^{title}\n(.*?)\n\n", hlo, re.M | re.S)
        sections[title] = {int(m.group(1)): m.group(2) for m in re.finditer(r"^(\d+) (.*)$", block.group(1), re.M)}
    files = {k: v.strip('"') for k, v in sections["FileNames"].items()}
    functions = {k: v.strip('"') for k, v in sections["FunctionNames"].items()}
    sources = {path: Path(path).read_text().splitlines() for path in files.values() if Path(path).exists()}

    def frame_phase(frame_id: int) -> str:
        seen = set()
        while frame_id and frame_id not in seen:
            seen.add(frame_id)
            frame = dict(kv.split("=") for kv in sections["StackFrames"][frame_id].strip("{}").split())
            loc = dict(
                kv.split("=") for kv in sections["FileLocations"][int(frame["file_location_id"])].strip("{}").split()
            )
            function = functions[int(loc["function_name_id"])]
            if function in PHASES:
                return PHASES[function]
            if function == "regulator_step":
                text = sources.get(files[int(loc["file_name_id"])], [])[int(loc["line"]) - 1 : int(loc["end_line"])]
                for key, phase in REGULATOR_STEP_LINES.items():
                    if key in " ".join(text):
                        return phase
            # The text prints the caller's id plus one (0 + 1 for the outermost frame), as checked on this
            # kernel: outer()'s frames name rls_update's frame that way.
            frame_id = int(frame["parent_frame_id"]) - 1
        return "other (loop, stresses, selects)"

    computations = {}  # fused computation -> [(phase, elements)]
    current = None
    for line in hlo.splitlines():
        head = re.match(r"^%?([\w.-]+) \(", line)
        if head and line.rstrip().endswith("{"):
            current = computations.setdefault(head.group(1), [])
            continue
        m = re.match(r"^\s*(?:ROOT )?%?[\w.-]+ = \w+\[([\d,]*)\]\S* (\w[\w-]*)\(.*stack_frame_id=(\d+)", line)
        if current is not None and m and m.group(2) not in ("parameter", "broadcast", "bitcast", "constant"):
            elements = int(np.prod([int(d) for d in m.group(1).split(",") if d])) if m.group(1) else 1
            current.append((frame_phase(int(m.group(3))), elements))
    out = {}
    for m in re.finditer(r"^\s*(?:ROOT )?%?([\w.-]+) = .*?(?:calls=%?([\w.-]+)|stack_frame_id=(\d+))", hlo, re.M):
        name, called, frame = m.groups()
        parts = computations.get(called, []) if called else [(frame_phase(int(frame)), 1)]
        total = sum(e for _, e in parts)
        if total:
            share = collections.Counter()
            for phase, e in parts:
                share[phase] += e / total
            out[name] = dict(share)
    return out


def _bytes(shape: str) -> int:
    """Bytes of an HLO array shape such as ``f64[8,8,64]`` (tuples and tokens: 0)."""
    m = re.match(r"(pred|[a-z]+)(\d*)\[([\d,]*)\]", shape)
    if not m:
        return 0
    item = 1 if m.group(1) == "pred" else int(m.group(2) or 8) // 8
    return item * int(np.prod([int(d) for d in m.group(3).split(",") if d]))


def _thunk_bytes(hlo: str, shapes: dict[str, str]) -> dict[str, int]:
    """What each instruction reads (its array operands) and writes (its result), in bytes, by name: the memory
    traffic of a thunk if nothing stays in registers between thunks."""
    out = {}
    for m in re.finditer(r"^\s*(?:ROOT )?%?([\w.-]+) = (\S+?\[[^\]]*\])\S* [\w-]+\(([^)]*)\)", hlo, re.M):
        operands = re.findall(r"%([\w.-]+)", m.group(3))
        out[m.group(1)] = _bytes(m.group(2)) + sum(_bytes(shapes.get(name, "")) for name in operands)
    return out


def _thunk_shapes(hlo: str) -> dict[str, str]:
    """The shape each instruction of the optimized HLO writes, by name."""
    return {m.group(1): m.group(2) for m in re.finditer(r"^\s*%?([\w.-]+) = (\S+?\[[^\]]*\])", hlo, re.M)}


if __name__ == "__main__":
    raise SystemExit(main())
