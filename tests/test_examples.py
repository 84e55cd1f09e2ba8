"""examples/finetune.py runs end to end (tiny settings) and its loss is finite."""
import re
import subprocess
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "finetune.py"


def test_finetune_example_smoke():
    out = subprocess.run([sys.executable, str(EXAMPLE), "--steps", "2", "--scenes", "2", "--val-scenes", "1",
                          "--images", "3", "--val-every", "1", "--threads", "2"],
                         capture_output=True, text=True, timeout=600, check=True).stdout
    assert "grafted SDM-UniPS" in out
    losses = [float(x) for x in re.findall(r"loss (\d+\.\d+)", out)]
    maes = [float(x) for x in re.findall(r"val MAE\s+(\d+\.\d+)", out)]
    assert len(losses) >= 2 and len(maes) == 3 and all(0 <= m <= 180 for m in maes)
