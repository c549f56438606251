"""The default study's results, column by column, against stored sha256 hashes: any change of rounding shows.

The hashes in tests/data/default_study_columns.json were made at commit 9fc9b14, before the package was laid
out by layer, so this test is what says that the refactor (and every later change that claims to keep the
numerics) changed no bit of it. A change that alters rounding on purpose must say so, re-run the analyses,
and rewrite the file: ``python tests/test_default_study.py --write``.

Bitwise results are a property of one XLA build on one instruction set (XLA:CPU compiles for the machine it
runs on), so the file records jaxlib, the machine and AVX-512; on another the test is skipped, saying why.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from pathlib import Path

import jaxlib
import numpy as np
import pytest

import jaxdelay as jd

STORED = Path(__file__).parent / "data" / "default_study_columns.json"


def column_hashes(columns: dict) -> dict[str, str]:
    return {
        name: hashlib.sha256(np.ascontiguousarray(col).tobytes() + str(col.dtype).encode()).hexdigest()
        for name, col in columns.items()
    }


def machine() -> dict:
    try:
        flags = open("/proc/cpuinfo").read().split("flags", 1)[1].split("\n", 1)[0].split()
    except (OSError, IndexError):
        flags = []
    return {"jaxlib": jaxlib.__version__, "machine": platform.machine(), "avx512f": "avx512f" in flags}


def test_the_default_study_is_bitwise_what_it_was():
    stored = json.loads(STORED.read_text())
    here = machine()
    differs = {k: (stored[k], v) for k, v in here.items() if stored[k] != v}
    if differs:
        pytest.skip(f"hashes were made on another XLA build or instruction set: {differs}")
    results = jd.run_sweep(jd.default_spec(), progress=False)
    hashes = column_hashes(results.columns)
    assert hashes.keys() == stored["columns"].keys()
    changed = sorted(name for name in hashes if hashes[name] != stored["columns"][name])
    assert not changed, f"columns that changed bits: {changed}"


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    data = json.loads(STORED.read_text())
    data.update(machine(), columns=column_hashes(jd.run_sweep(jd.default_spec(), progress=False).columns))
    STORED.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    print(f"wrote {STORED}")
