"""Load-time peak memory on a mid-size random checkpoint (~200 MB), measured in a subprocess.

``benchmarks/load.py --single-process`` loads the file with each loader in one fresh process and reports the
kernel's peak resident set (VmHWM, reset before each load) above the level before it, after every parameter
was read once. Bands: one copy of the kept weights (+5 % + 32 MiB for the Python objects), never the second
copy the old path made; the old path itself is measured to show the band separates the two.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "load.py"


def _one_copy(row: dict) -> bool:
    return 0.95 * row["kept_mib"] <= row["peak_mib"] <= 1.05 * row["kept_mib"] + 32


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux /proc/self/clear_refs")
def test_loading_holds_one_copy_of_the_weights(tmp_path):
    out = tmp_path / "rows.json"
    done = subprocess.run([sys.executable, str(BENCH), "--preset", "mid", "--formats", "pt", "--single-process",
                           "--cases", "meta,meta_bf16,vggt,copy", "--workdir", str(tmp_path), "--json", str(out),
                           "--threads", "1"], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = {r["case"]: r for r in json.loads(out.read_text())}
    meta, bf16, vggt, copy = rows["meta"], rows["meta_bf16"], rows["vggt"], rows["copy"]
    assert meta["kept_mib"] > 190 and meta["dtypes"] == ["float32"] and meta["on_meta"] == 0
    assert _one_copy(meta), meta  # GeoUniPS.from_pretrained: the mapped file is the model
    assert bf16["dtypes"] == ["bfloat16"] and abs(bf16["kept_mib"] - meta["kept_mib"] / 2) < 1
    assert _one_copy(bf16), bf16  # bf16 weights only: the fp32 tensors were never all resident
    assert vggt["file_mib"] > 1.7 * vggt["kept_mib"] and _one_copy(vggt), vggt  # the heads were never read
    assert copy["peak_mib"] > 1.8 * copy["kept_mib"], copy  # the old path: two copies (the band tells them apart)
