"""One road for weights (issue 35): a file's kind recognised in one place, a file's own preset checked alone, and
``GeoUniPS.from_pretrained`` the one entry that ``load_model``, the Table-4 reader and ``train --init`` go through."""

from __future__ import annotations

import inspect
import json
import logging
import shutil
from pathlib import Path

import pytest
import torch
from helpers import save_micro_checkpoint

from geoprior import CheckpointError, GeoUniPS
from geoprior.checkpoint import read_weights_file, save_safetensors
from geoprior.cli import main
from geoprior.cli import weights as weights_cli
from geoprior.cli.demo import describe_checkpoint
from geoprior.models import geounips, sidecar
from geoprior.models.pretrained import load_model
from geoprior.models.sidecar import CHECKPOINT_FORMAT, identify_weights, read_sidecar, settings_metadata
from geoprior.train import model_setup
from geoprior.train.model_setup import load_init, model_state
from geoprior.train.table4 import load_run


@pytest.fixture(scope="module")
def micro() -> GeoUniPS:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return GeoUniPS.from_preset("micro").eval()


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_the_kind_of_a_weights_file_is_recognised_in_one_place(micro, tmp_path: Path) -> None:
    state = micro.state_dict()
    objects = {
        "geounips": {"module." + k: v for k, v in state.items()},  # also holds VGGT's sentinel: a whole model first
        "vggt-1b": {"aggregator.camera_token": torch.zeros(1, 2, 1, 8), "camera_head.w": torch.zeros(1)},
        "training": {"format": CHECKPOINT_FORMAT, "step": 3, "model": state, "optimizer": {}},
        "moge": {"model_config": {"encoder": "dinov2_vits14"}, "model": {"backbone.cls_token": torch.zeros(1, 1, 8)}},
        "other": {"conv1.weight": torch.zeros(4, 3, 3, 3)},
    }
    for name, obj in objects.items():
        assert identify_weights(obj).name == name
        torch.save(obj, tmp_path / f"{name}.pt")
        assert identify_weights(read_weights_file(tmp_path / f"{name}.pt")).name == name
    save_safetensors(micro, tmp_path / "w.safetensors")
    assert identify_weights(read_weights_file(tmp_path / "w.safetensors")).name == "geounips"
    assert identify_weights({"state_dict": objects["geounips"]}).name == "geounips"  # a lone wrapper is looked into
    for name, said in (("vggt-1b", "VGGT-1B"), ("training", "training checkpoint"), ("moge", "MoGe")):
        with pytest.raises(CheckpointError, match=f"{name}.pt: this is .*{said}.*not a GeoUniPS checkpoint"):
            GeoUniPS.from_pretrained(tmp_path / f"{name}.pt")
    with pytest.raises(CheckpointError, match="other.pt: not a GeoUniPS checkpoint"):
        GeoUniPS.from_pretrained(tmp_path / "other.pt")


def test_known_weights_of_another_network_are_refused_before_any_download(monkeypatch: pytest.MonkeyPatch) -> None:
    """GeoUniPS.from_pretrained("lino-unips"): a known entry that is no GeoUniPS model is refused with its loader
    named before the Hub is asked for the file (gigabytes for nothing)."""
    from geoprior import hub

    asked: list[tuple] = []
    monkeypatch.setattr(hub, "_download", lambda *args: asked.append(args) or (_ for _ in ()).throw(
        AssertionError(f"downloaded {args}")))
    for name in ("lino-unips", "houyuanchen/lino", "vggt-1b"):
        with pytest.raises(CheckpointError, match=f"{name}: known weights .* are not a GeoUniPS model"):
            GeoUniPS.from_pretrained(name)
    assert asked == []
    with pytest.raises(AssertionError, match="downloaded"):  # another file of a known repo: not the entry's weights
        GeoUniPS.from_pretrained("facebook/VGGT-1B", filename="geounips_finetune.safetensors")
    assert len(asked) == 1


def test_a_file_that_names_its_preset_is_checked_against_that_preset_alone(micro, tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    checked: list[list[str] | None] = []
    match_presets = geounips.match_presets
    monkeypatch.setattr(geounips, "match_presets",
                        lambda sd, presets=None: checked.append(presets) or match_presets(sd, presets))
    settings = {"preset": "micro", "inference": {"max_res": 48}}
    path = save_safetensors(micro, tmp_path / "w.safetensors", metadata=settings_metadata(settings))
    model = GeoUniPS.from_pretrained(path)
    assert model.preset == "micro" and checked == [["micro"]]  # no other preset built or compared
    assert model.pretrained_settings == settings and model.inference_defaults.max_res == 48
    stale = save_safetensors(micro, tmp_path / "stale.safetensors", metadata=settings_metadata({"preset": "tiny"}))
    checked.clear()
    assert GeoUniPS.from_pretrained(stale).preset == "micro"  # a preset that does not fit is inferred, as before
    assert checked == [["tiny"], None]


def test_load_model_and_the_table4_reader_read_the_settings_once(micro, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """They take what from_pretrained read (``model.pretrained_settings``) instead of reading the file again."""
    reads: list[Path] = []
    header = sidecar.safetensors_metadata
    monkeypatch.setattr(sidecar, "safetensors_metadata", lambda path: reads.append(Path(path)) or header(path))
    path = save_safetensors(micro, tmp_path / "w.safetensors",
                            metadata=settings_metadata({"preset": "micro", "inference": {"tile_size": 32}}))
    model, source = load_model(path)
    assert source["preset"] == "micro" and model.inference_defaults.tile_size == 32 and reads == [path]
    reads.clear()
    model, cfg, note = load_run(path)
    assert cfg.preset == "micro" and cfg.image_size == 32 and note == "shipped w.safetensors" and reads == [path]
    wrong = save_safetensors(micro, tmp_path / "wrong.safetensors", metadata=settings_metadata({"preset": "tiny"}))
    with pytest.raises(CheckpointError, match="names preset 'tiny', but its tensors are preset 'micro'"):
        load_run(wrong)


def _spy(monkeypatch: pytest.MonkeyPatch, owner: object, name: str) -> list[Path]:
    """The first argument (a path) of every call of ``owner.name`` from now on (a classmethod stays one)."""
    calls: list[Path] = []
    attribute = inspect.getattr_static(owner, name)
    function = attribute.__func__ if isinstance(attribute, classmethod) else attribute

    def spy(*args, **kwargs):
        calls.append(Path(args[1] if isinstance(attribute, classmethod) else args[0]))
        return function(*args, **kwargs)

    monkeypatch.setattr(owner, name, classmethod(spy) if isinstance(attribute, classmethod) else spy)
    return calls


def test_load_model_the_table4_reader_and_convert_take_the_one_road(micro, tmp_path: Path, capsys,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """load_model and table4's shipped reader call GeoUniPS.from_pretrained; convert writes what read_pretrained
    (from_pretrained's own reading) found; none of them reads the file's settings or matches presets on its own."""
    path = save_safetensors(micro, tmp_path / "w.safetensors",
                            metadata=settings_metadata({"preset": "micro", "inference": {"tile_size": 32}}))
    loads = _spy(monkeypatch, GeoUniPS, "from_pretrained")
    reads = _spy(monkeypatch, geounips, "read_pretrained")
    model, source = load_model(path)
    assert loads == [path] and reads == [path] and source["checkpoint"] == str(path)
    assert _same_weights(model, micro) and model.pretrained_path == path
    loads.clear(), reads.clear()
    model, cfg, _ = load_run(path)
    assert loads == [path] and reads == [path] and _same_weights(model, micro) and cfg.image_size == 32
    loads.clear(), reads.clear()
    monkeypatch.setattr(weights_cli, "read_pretrained", geounips.read_pretrained)  # the module's name, spied
    assert main(["convert", str(path), str(tmp_path / "out.safetensors")]) == 0
    assert reads == [path] and loads == [] and "preset micro" in capsys.readouterr().out
    assert read_sidecar(tmp_path / "out.safetensors") == read_sidecar(path)


def test_init_from_a_whole_model_reads_it_as_from_pretrained_does(micro, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(model_setup, "read_pretrained", geounips.read_pretrained)
    calls = _spy(monkeypatch, model_setup, "read_pretrained")
    ckpt = save_micro_checkpoint(tmp_path / "ckpt.pytmodel")
    fresh = GeoUniPS.from_preset("micro")
    load_init(fresh, ckpt)
    assert calls == [ckpt] and _same_weights(fresh, GeoUniPS.from_pretrained(ckpt, "micro"))
    calls.clear()
    full = {"format": CHECKPOINT_FORMAT, "step": 7, "model": model_state(micro, include_frozen=True)}
    torch.save(full, tmp_path / "full.pt")
    load_init(fresh, tmp_path / "full.pt")  # a training checkpoint that kept every tensor
    assert _same_weights(fresh, micro) and calls == []
    torch.save(full | {"model": model_state(micro, include_frozen=False)}, tmp_path / "part.pt")
    with pytest.raises(CheckpointError, match="without frozen weights cannot initialise"):
        load_init(fresh, tmp_path / "part.pt")
    torch.save({"conv1.weight": torch.zeros(4, 3, 3, 3)}, tmp_path / "resnet.pth")
    with pytest.raises(CheckpointError, match="resnet.pth: not a GeoUniPS checkpoint"):
        load_init(fresh, tmp_path / "resnet.pth")


def test_a_copy_of_our_weights_without_its_sidecar_runs_as_the_original(micro, tmp_path: Path,
                                                                         caplog: pytest.LogCaptureFixture) -> None:
    """What we write carries its preset and inference settings in its header: a copy alone loads as the original,
    a sidecar that says otherwise loses to the file, and old weights that have only a sidecar still load."""
    settings = {"preset": "micro", "inference": {"max_res": 48, "tile_size": 16}, "what": "a micro model"}
    ours = save_safetensors(micro, tmp_path / "ours.safetensors", metadata=settings_metadata(settings))
    alone = tmp_path / "copy" / "ours.safetensors"
    alone.parent.mkdir()
    shutil.copy(ours, alone)
    assert not alone.with_suffix(".json").exists()
    model = GeoUniPS.from_pretrained(alone)
    assert model.preset == "micro" and model.pretrained_settings == settings and _same_weights(model, micro)
    assert (model.inference_defaults.max_res, model.inference_defaults.tile_size) == (48, 16)
    assert describe_checkpoint(alone, model.pretrained_settings) == describe_checkpoint(alone) == "a micro model"
    # a sidecar beside the copy that says otherwise on every key: the file wins on each, and the log says so
    alone.with_suffix(".json").write_text(json.dumps({"preset": "tiny", "inference": {"max_res": 96, "tile_size": 16},
                                                      "what": "stale notes"}))
    with caplog.at_level(logging.WARNING, logger="geoprior.models.sidecar"):
        model = GeoUniPS.from_pretrained(alone)
    assert model.preset == "micro" and model.pretrained_settings == settings and model.inference_defaults.max_res == 48
    assert "ours.json says otherwise on preset, what, inference.max_res: the weights' own header" in caplog.text
    # an old file: no header, its sidecar alone says how to run it
    old = save_safetensors(micro, tmp_path / "old.safetensors")
    old.with_suffix(".json").write_text(json.dumps({"preset": "micro", "inference": {"max_res": 40}}))
    model = GeoUniPS.from_pretrained(old)
    assert model.preset == "micro" and model.inference_defaults.max_res == 40 and _same_weights(model, micro)
    model, source = load_model(old)
    assert source["preset"] == "micro" and model.pretrained_settings == {"preset": "micro",
                                                                         "inference": {"max_res": 40}}
