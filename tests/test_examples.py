"""examples/finetune.py runs end to end (tiny settings) and its validation error falls; the demo-model recipe
(examples/demo_recipe.sh) runs every stage but ``ship`` on a tiny budget and writes its tables."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "finetune.py"
RECIPE = EXAMPLE.with_name("demo_recipe.sh")


def test_finetune_example_smoke():
    out = subprocess.run([sys.executable, str(EXAMPLE), "--steps", "2", "--scenes", "2", "--val-scenes", "1",
                          "--images", "3", "--val-every", "1", "--threads", "2"],
                         capture_output=True, text=True, timeout=600, check=True).stdout
    assert "grafted SDM-UniPS" in out
    losses = [float(x) for x in re.findall(r"loss (\d+\.\d+)", out)]
    maes = [float(x) for x in re.findall(r"val MAE\s+(\d+\.\d+)", out)]
    assert len(losses) >= 2 and len(maes) == 3
    # measured 2026-12-16 (these settings): 136.0 (random SDM-UniPS weights) -> 67.1 -> 43.3 deg. The band asks
    # for at least half of the measured 93-degree fall; a model that does not learn stays near 136.
    assert 120 <= maes[0] <= 150
    assert maes[-1] < maes[0] - 45 and maes[-1] < maes[1] + 5


def test_demo_recipe_runs_every_stage_on_a_tiny_budget(tmp_path: Path):
    pytest.importorskip("mitsuba", reason="the recipe renders its data with mitsuba (pip install mitsuba)")
    runs = tmp_path / "runs"
    # the smallest budget that runs every stage: 2-step runs on 2 + 2 scenes, one held-out scene per camera, three
    # image counts, no memory estimate before the first step (tests/test_train_cost.py checks it)
    env = dict(os.environ, PY=sys.executable, RUNS=str(runs), TRAIN_SCENES="2", TEST_SCENES="1", STEPS="2",
               PRE_STEPS="2", CAPTURE_STEPS="3", KS="1,4,16", ESTIMATE="0", FIELD_SCENES="2", FIELD_STEPS="2",
               CROPS_STEPS="2", FIELD_SIZE="32")
    stages = ["render", "train", "eval",  # "train": (pretrain, then prior) beside light and random, as by default;
              "capture", "capture_prior", "eval_capture",
              # not "ship" / "ship_field" (they write geoprior/weights) nor "real_field" (minutes)
              "field_data", "field", "field_crops", "eval_field"]
    log = subprocess.run(["bash", str(RECIPE), *stages], env=env, capture_output=True, text=True, timeout=1800)
    logs = "".join(p.read_text()[-1500:] for p in sorted((runs / "logs").glob("*.log")))
    assert log.returncode == 0, log.stdout[-2000:] + log.stderr[-2000:] + logs
    assert (runs / "pretrain" / "backbone.safetensors").is_file()
    prior_config = json.loads((runs / "dual_prior" / "config.json").read_text())
    assert prior_config["init"].endswith("backbone.safetensors") and prior_config["init_projector"]
    table = json.loads((runs / "table4.json").read_text())
    assert table["ks"] == [1, 4, 16] and table["tests"] == {str(runs / "data" / "test_persp"): 1,
                                                                  str(runs / "data" / "test_ortho"): 1}
    rows = table["runs"]
    assert len(rows) == 4 and all(row["note"] == "final" or row["note"].startswith("shipped") for row in rows.values())
    means = {label.split("=")[0]: row["mean"] for label, row in rows.items()}
    shipped = means.pop("shipped demo model today")
    # measured 2026-12-21 (2-step runs on 2 + 2 scenes, one held-out scene per camera): light only 50.9-52.1, random
    # prior 45.4-48.1, pretrained prior 42.2-43.3 deg; the shipped model 15.43 (K=1) ... 12.67 (K=16). A 2-step run
    # is nearly untrained: it must stay far from the shipped model, which must reach its own figures.
    assert shipped["K=1"] == pytest.approx(15.43, abs=3.0) and shipped["K=16"] == pytest.approx(12.67, abs=3.0)
    for label, mean in means.items():
        assert all(35.0 <= mae <= 65.0 for mae in mean.values()), (label, mean)
        assert all(mean[k] > shipped[k] + 20.0 for k in shipped), (label, mean)
    capture = runs / "dual_prior_capture"  # the prior run's copy, continued from step 2 to 3 on four folders
    config = json.loads((capture / "config.json").read_text())
    assert config["steps"] == 3 and config["decay_every_epochs"] == 4 and len(config["data"]) == 4
    assert ((capture / "model_step2.safetensors").read_bytes()
            == (runs / "dual_prior" / "model.safetensors").read_bytes())
    assert (capture / "model.safetensors").read_bytes() != (capture / "model_step2.safetensors").read_bytes()
    lights = [json.loads(p.read_text())["lights"] for p in (runs / "data").glob("*_cap_*/*/scene.json")]
    assert len(lights) == 2 * 2 + 2 * 1 and {
        light["type"] for scene in lights for image in scene for light in image} <= {"directional", "point"}
    table = json.loads((runs / "table_capture.json").read_text())
    assert len(table["tests"]) == 3 and len(table["runs"]) == 4
    assert all(row["note"] == "final" for row in table["runs"].values())
    woodham = json.loads((runs / "table_capture_woodham.json").read_text())["runs"]["least squares (calibrated)"]
    assert set(woodham["mean"]) == {"K=4", "K=16"}  # the scene has 16 images; K = 16 uses all of them
    field = json.loads((runs / "field" / "config.json").read_text())  # the shipped model, fine-tuned on 32² crops
    assert field["steps"] == 2 and field["image_size"] == 32 and len(field["data"]) == 4
    assert field["init"].endswith("demo.safetensors") and field["interior_crops"] == 0
    crops = json.loads((runs / "field_crops" / "config.json").read_text())  # the field run, again with inner crops
    assert crops["init"] == str(runs / "field" / "model.safetensors") and crops["interior_crops"] == 0.5
    assert crops["steps"] == 2
    scenes = [json.loads(p.read_text()) for p in (runs / "data").glob("*_field*/*/scene.json")]
    assert len(scenes) == 2 * 2 + 2 * 1 and all("exposure" in scene for scene in scenes)
    assert {light["type"] for scene in scenes for image in scene["lights"] for light in image} == {"directional"}
    table = json.loads((runs / "table_field.json").read_text())
    assert len(table["tests"]) == 4 and set(table["runs"]) == {"shipped", "field", "field_crops"}
