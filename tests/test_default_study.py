"""The default study's results, column by column, against stored sha256 hashes: any change of rounding shows.

The hashes in tests/data/default_study_columns.json were made by the code of commit 9fc9b14, before the package
was laid out by layer, so this test is what says that the refactor (and every later change that claims to keep
the numerics) changed no bit of it. The rate columns, which 9fc9b14 does not have, were made by the code of the
commit that added them (57415eb), at which every older column still had its 9fc9b14 hash. A change that alters
rounding on purpose must say so, re-run the analyses, and rewrite the file: ``python tests/test_default_study.py
--write``, which rewrites the entry of the machine it runs on and no other.

Bitwise results are a property of one XLA build on one instruction set (XLA:CPU compiles for the machine it
runs on), so the file holds one entry per instruction-set class (``avx512``: the CPU has AVX-512F; ``avx2``: AVX2
without it; ``other``: neither), each with the jaxlib and machine its hashes were made with. On a machine of a
class the file has no entry for, or of another jaxlib or machine, the test is skipped, saying why.
"""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
import sys
from pathlib import Path

import jax
import jaxlib
import numpy as np
import pytest

import jaxdelay as jd

STORED = Path(__file__).parent / "data" / "default_study_columns.json"
#: Columns added after the stored hashes were made, with no hash of their own (every older column keeps its
#: hash, so adding them is checked to change no bit of the others): the decade crossings and the transient rate.
UNHASHED = frozenset(
    ("decade1_step", "decade2_step", "decade3_step", "decade6_step", "transient_rate", "transient_defined")
)


def column_hashes(columns: dict) -> dict[str, str]:
    return {
        name: hashlib.sha256(np.ascontiguousarray(col).tobytes() + str(col.dtype).encode()).hexdigest()
        for name, col in columns.items()
    }


def cpu_flags() -> list[str]:
    try:
        return Path("/proc/cpuinfo").read_text().split("flags", 1)[1].split("\n", 1)[0].split()
    except (OSError, IndexError):
        return []


def instruction_set_class(flags: list[str]) -> str:
    """``"avx512"`` (AVX-512F), ``"avx2"`` (AVX2 without AVX-512F) or ``"other"``: what XLA:CPU compiles for."""
    if "avx512f" in flags:
        return "avx512"
    return "avx2" if "avx2" in flags else "other"


def machine() -> dict:
    """What a class entry's hashes are valid for besides the class: the XLA build and the machine."""
    return {"jaxlib": jaxlib.__version__, "machine": platform.machine()}


def stored_entry(stored: dict, cls: str) -> tuple[dict | None, str]:
    """The entry for class ``cls`` and this machine, or ``None`` and why there is none."""
    classes = stored["classes"]
    if cls not in classes:
        return None, (
            f"no hashes for this machine's instruction-set class {cls!r} (the file has {', '.join(sorted(classes))}); "
            "python tests/test_default_study.py --write adds them"
        )
    entry, here = classes[cls], machine()
    differs = {k: (entry[k], v) for k, v in here.items() if entry[k] != v}
    if differs:
        return None, f"the {cls} hashes were made on another XLA build or machine: {differs}"
    return entry, ""


def test_the_machines_instruction_set_class():
    assert instruction_set_class(["sse2", "avx2", "avx512f", "avx512dq"]) == "avx512"
    assert instruction_set_class(["sse2", "fma", "avx2"]) == "avx2"
    assert instruction_set_class(["sse2", "avx"]) == "other" and instruction_set_class([]) == "other"


def test_a_class_without_hashes_is_skipped_saying_so():
    stored = json.loads(STORED.read_text())
    assert set(stored["classes"]) == {"avx2", "avx512"}
    entry, why = stored_entry(stored, "other")
    assert entry is None and "no hashes for this machine's instruction-set class 'other'" in why
    assert "avx2, avx512" in why
    assert stored["classes"]["avx2"]["columns"].keys() == stored["classes"]["avx512"]["columns"].keys()


def test_the_default_study_is_bitwise_what_it_was():
    cls = instruction_set_class(cpu_flags())
    entry, why = stored_entry(json.loads(STORED.read_text()), cls)
    if entry is None:
        pytest.skip(why)
    results = jd.run_sweep(jd.default_spec(), progress=False)
    hashes = {name: h for name, h in column_hashes(results.columns).items() if name not in UNHASHED}
    assert hashes.keys() == entry["columns"].keys()
    assert UNHASHED <= results.columns.keys()
    changed = sorted(name for name in hashes if hashes[name] != entry["columns"][name])
    assert not changed, f"columns that changed bits ({cls} hashes): {changed}"


def _commit() -> str:
    try:
        command = ["git", "describe", "--always", "--dirty"]
        return subprocess.run(command, cwd=STORED.parent, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    data = json.loads(STORED.read_text())
    cls = instruction_set_class(cpu_flags())
    data["classes"][cls] = {
        **machine(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "made_at_commit": _commit(),
        "columns": {
            name: h
            for name, h in column_hashes(jd.run_sweep(jd.default_spec(), progress=False).columns).items()
            if name not in UNHASHED
        },
    }
    STORED.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    print(f"wrote the {cls} entry of {STORED}")
