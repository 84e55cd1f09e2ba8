"""A checkpoint's sidecar is checked on load: a wrong type, range or key is an error naming the file and the key
(``geoprior predict`` prints it in one line), never a traceback, a default or ``"no"`` read as true (issue 32)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import FAST, run_cli, save_micro_checkpoint, write_sphere_object

from geoprior.models.pretrained import DEMO_WEIGHTS, InferenceDefaults, read_sidecar
from geoprior.models.sidecar import check_sidecar

BAD = {
    "inference a string": ({"inference": "fast"}, ['"inference"', "JSON object", "'fast'"]),
    "max_res a word": ({"inference": {"max_res": "big"}}, ['"inference"."max_res"', "positive integer", "'big'"]),
    "max_res zero": ({"inference": {"max_res": 0}}, ['"max_res"', "got 0"]),
    "tile_size a float": ({"inference": {"tile_size": 64.5}}, ['"tile_size"', "64.5"]),
    "pixel_samples true": ({"inference": {"pixel_samples": True}}, ['"pixel_samples"', "True"]),
    "scalable a string": ({"inference": {"scalable": "no"}}, ['"scalable"', "true or false", "'no'"]),
    "scalable a number": ({"inference": {"scalable": 1}}, ['"scalable"', "got 1"]),
    "a misspelt key": ({"inference": {"max_resolution": 64}}, ['"max_resolution"', "not a setting", "max_res"]),
    "preset a number": ({"preset": 3}, ['"preset"', "got 3"]),
    "a list": ([1, 2], ["JSON object", "list"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_sidecar_names_the_file_and_the_key(case: str, tmp_path: Path) -> None:
    data, fragments = BAD[case]
    (tmp_path / "ckpt.json").write_text(json.dumps(data))
    with pytest.raises(ValueError) as caught:
        read_sidecar(tmp_path / "ckpt.safetensors")
    for fragment in [str(tmp_path / "ckpt.json"), *fragments]:
        assert fragment in str(caught.value), (case, str(caught.value))


def test_good_sidecars_read_as_they_say(tmp_path: Path) -> None:
    shipped = read_sidecar(DEMO_WEIGHTS)
    assert shipped["preset"] == "demo" and "what" in shipped  # notes are kept
    data = {"preset": "micro", "inference": {"max_res": 48, "tile_size": 32, "scalable": False}, "notes": [1]}
    assert check_sidecar(data, "x.json") is data
    defaults = InferenceDefaults.from_sidecar(data)
    assert (defaults.max_res, defaults.tile_size, defaults.scalable) == (48, 32, False)
    assert read_sidecar(tmp_path / "none.safetensors") == {}
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(ValueError, match="dir.json: the checkpoint's sidecar is not a readable file"):
        read_sidecar(tmp_path / "dir.safetensors")
    (tmp_path / "bytes.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(ValueError, match="bytes.json: unreadable checkpoint sidecar"):
        read_sidecar(tmp_path / "bytes.safetensors")


@pytest.mark.parametrize("inference", ["fast", {"max_res": "big"}, {"scalable": "no"}])
def test_predict_reports_a_bad_sidecar_in_one_line(inference, tmp_path: Path, capsys) -> None:
    folder = write_sphere_object(tmp_path / "sphere.data", num_images=3, size=(24, 24))
    ckpt = save_micro_checkpoint(tmp_path / "ckpt.pytmodel")
    (tmp_path / "ckpt.json").write_text(json.dumps({"preset": "micro", "inference": inference}))
    status, _, stderr = run_cli(capsys, "predict", folder, "-o", tmp_path / "out", "--checkpoint", ckpt, *FAST)
    assert status == 1 and "Traceback" not in stderr
    assert "ckpt.json" in stderr and '"inference"' in stderr
    assert not (tmp_path / "out" / "sphere").exists()


def test_weights_carry_their_own_settings(tmp_path: Path, capsys) -> None:
    """Issue 35: a .safetensors we write holds its preset and inference settings in its header, so a copy without
    the sidecar runs as the original; where a sidecar beside it says otherwise, the file wins."""
    import shutil

    from geoprior.checkpoint import safetensors_metadata
    from geoprior.models import GeoUniPS
    from geoprior.models.sidecar import SETTINGS_KEY

    src = save_micro_checkpoint(tmp_path / "ckpt.pytmodel")
    src.with_suffix(".json").write_text(json.dumps({"preset": "micro", "inference": {"max_res": 64, "tile_size": 32},
                                                    "what": "a micro test model"}))
    status, _, stderr = run_cli(capsys, "convert", src, tmp_path / "w.safetensors")
    assert status == 0, stderr
    stored = json.loads(safetensors_metadata(tmp_path / "w.safetensors")[SETTINGS_KEY])
    assert stored == {"preset": "micro", "inference": {"max_res": 64, "tile_size": 32}, "what": "a micro test model"}
    alone = tmp_path / "copy" / "w.safetensors"
    alone.parent.mkdir()
    shutil.copy(tmp_path / "w.safetensors", alone)  # the weights without their sidecar
    model = GeoUniPS.from_pretrained(alone)
    assert model.preset == "micro" and model.inference_defaults == InferenceDefaults(max_res=64, tile_size=32)
    alone.with_suffix(".json").write_text(json.dumps({"inference": {"max_res": 128, "pixel_samples": 500}}))
    settings = read_sidecar(alone)
    assert settings["inference"] == {"max_res": 64, "tile_size": 32, "pixel_samples": 500}  # the file wins on max_res
    with pytest.raises(ValueError, match="not a setting"):
        from geoprior.models.sidecar import settings_metadata

        settings_metadata({"inference": {"speed": "fast"}})
