"""Weights by name, fully offline: a Hugging Face cache laid out on disk by the test, HF_HUB_OFFLINE=1."""
from __future__ import annotations

import hashlib
import json
import socket
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from geoprior import CheckpointError, GeometryBranch, GeoUniPS
from geoprior.cli import main
from geoprior.hub import (
    ChecksumMismatchError,
    WeightsNotFoundError,
    cached_path,
    parse_hub_spec,
    resolve_weights,
    sha256_of,
)

COMMIT = "0123456789abcdef0123456789abcdef01234567"
OTHER = "89abcdef0123456789abcdef0123456789abcdef"


def lay_out_cache(cache: Path, repo_id: str, files: dict[str, bytes], *, commit: str = COMMIT,
                  ref: str | None = "main") -> Path:
    """The Hub cache's own layout: models--org--name/{blobs/<sha256>, snapshots/<commit>/<file> -> blob, refs/<ref>}."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    (repo / "blobs").mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
        blob.write_bytes(data)
        link = repo / "snapshots" / commit / name
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(Path("../" * (name.count("/") + 2)) / "blobs" / blob.name)
    if ref:
        (repo / "refs").mkdir(exist_ok=True)
        (repo / "refs" / ref).write_text(commit)
    return repo / "snapshots" / commit


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """An empty Hub cache in tmp, offline mode, and any socket connection made an error."""
    root = tmp_path / "hub"
    root.mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(root))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")

    def no_network(*args, **kwargs):
        raise AssertionError("a test tried to reach the network")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    return root


def _bytes_of(obj, tmp_path: Path, name: str) -> bytes:
    torch.save(obj, tmp_path / name)
    return (tmp_path / name).read_bytes()


def _vggt_file(src: GeometryBranch, tmp_path: Path) -> bytes:
    sd = {"aggregator." + k: v for k, v in src.backbone.state_dict().items()}
    sd["depth_head.norm.weight"] = torch.zeros(3)  # a head: never read
    return _bytes_of(sd, tmp_path, "vggt.pt")


def test_known_names_and_repo_ids_resolve_from_the_offline_cache(cache, tmp_path):
    torch.manual_seed(0)
    src = GeometryBranch.from_preset("micro")
    snapshot = lay_out_cache(cache, "facebook/VGGT-1B", {"model.pt": _vggt_file(src, tmp_path)})
    for name in ("vggt-1b", "facebook/VGGT-1B", "hf://facebook/VGGT-1B/model.pt", f"facebook/VGGT-1B@{COMMIT}",
                 "hf://facebook/VGGT-1B@main/model.pt"):
        assert resolve_weights(name) == snapshot / "model.pt", name
    assert cached_path("facebook/VGGT-1B", "model.pt") == snapshot / "model.pt"
    branch = GeometryBranch.from_vggt("facebook/VGGT-1B", preset="micro")
    for k, v in src.backbone.state_dict().items():
        assert torch.equal(branch.backbone.state_dict()[k], v), k


def test_from_pretrained_by_repo_id_revision_and_file(cache, tmp_path):
    torch.manual_seed(0)
    model = GeoUniPS.from_preset("micro").eval()
    official = _bytes_of({"module." + k: v for k, v in model.state_dict().items()}, tmp_path, "ckpt.pytmodel")
    lay_out_cache(cache, "marcotam2002/geounips", {"ckpt.pytmodel": official})
    lay_out_cache(cache, "marcotam2002/geounips", {"sub/other.pt": official}, commit=OTHER, ref="v2")
    images, mask = torch.rand(1, 2, 3, 28, 28, generator=torch.Generator().manual_seed(0)), None
    expected = model.state_dict()
    for name, kw in (("geounips", {}), ("marcotam2002/geounips", {}), ("marcotam2002/geounips@v2/sub/other.pt", {}),
                     ("marcotam2002/geounips", {"revision": "v2", "filename": "sub/other.pt"})):
        loaded = GeoUniPS.from_pretrained(name, "micro", **kw)
        state = loaded.state_dict()  # every tensor, exactly (a forward below shows it is the same network)
        assert state.keys() == expected.keys() and all(torch.equal(state[k], expected[k]) for k in expected), name
    assert torch.equal(loaded(images, mask, generator=1), model(images, mask, generator=1))
    with pytest.raises(ValueError, match="names filename"):
        resolve_weights("hf://marcotam2002/geounips/ckpt.pytmodel", filename="other.pt")


def test_checksums_are_verified(cache, tmp_path):
    data = _bytes_of({"w": torch.arange(4.0)}, tmp_path, "w.pt")
    good = hashlib.sha256(data).hexdigest()
    snapshot = lay_out_cache(cache, "org/weights", {"w.pt": data})
    assert resolve_weights("hf://org/weights/w.pt", sha256=good) == snapshot / "w.pt"
    assert resolve_weights(tmp_path / "w.pt", sha256="SHA256:" + good.upper()) == tmp_path / "w.pt"
    assert sha256_of(tmp_path / "w.pt") == good
    bad = "0" * 64
    for name in ("hf://org/weights/w.pt", tmp_path / "w.pt"):
        with pytest.raises(ChecksumMismatchError, match=f"{good} differs from the expected {bad}"):
            resolve_weights(name, sha256=bad)
    with pytest.raises(ChecksumMismatchError, match="w.pt"):
        GeoUniPS.from_pretrained(tmp_path / "w.pt", "micro", sha256=bad)


def test_missing_file_offline_says_what_and_how_to_pass_a_path(cache, tmp_path):
    lay_out_cache(cache, "facebook/VGGT-1B", {"config.json": b"{}"})
    with pytest.raises(WeightsNotFoundError) as err:
        GeometryBranch.from_vggt("vggt-1b", preset="micro")
    msg = str(err.value)
    assert "'model.pt'" in msg and "facebook/VGGT-1B" in msg and "HF_HUB_OFFLINE" in msg and "pass its path" in msg
    with pytest.raises(WeightsNotFoundError, match="houyuanchen/lino is not in the Hub cache .*'lino.pth'"):
        resolve_weights("lino-unips")  # repo never downloaded
    with pytest.raises(FileNotFoundError, match="file 'x.pt' of facebook/VGGT-1B"):  # the error is a FileNotFoundError
        resolve_weights("facebook/VGGT-1B", filename="x.pt")


def test_repo_id_typo_suggests_the_right_one(cache, tmp_path):
    lay_out_cache(cache, "org/my-weights", {"w.pt": b"x"})
    for typo, right in (("facebok/VGGT-1B", "facebook/VGGT-1B"), ("facebook/VGGT1B", "facebook/VGGT-1B"),
                        ("org/my-weigths", "org/my-weights")):
        with pytest.raises(WeightsNotFoundError, match=f"Did you mean '{right}'"):
            resolve_weights(typo, filename="w.pt")


def test_local_files_folders_and_unknown_names(cache, tmp_path):
    folder = tmp_path / "ckpt"
    folder.mkdir()
    (folder / "notes.txt").write_text("not weights")
    (folder / "a.safetensors").write_bytes(b"x")
    assert resolve_weights(folder) == folder / "a.safetensors"
    (folder / "b.pt").write_bytes(b"x")
    with pytest.raises(WeightsNotFoundError, match="several weight files .*a.safetensors, b.pt"):
        resolve_weights(folder)
    assert resolve_weights(folder, filename="b.pt") == folder / "b.pt"
    for missing in ("checkpoint/ckpt.pytmodel", "ckpt.pytmodel", "geounip", str(tmp_path / "absent.pt"),
                    "runs/micro/model.safetensors", "org/weights/w.pt"):  # a path with two slashes is a path
        with pytest.raises(WeightsNotFoundError, match="checkpoint not found"):
            resolve_weights(missing)
    with pytest.raises(WeightsNotFoundError, match="not on the Hugging Face Hub.*SDM-UniPS"):
        resolve_weights("sdm-unips")
    with pytest.raises(ValueError, match="not a Hub repo id"):
        parse_hub_spec("org/name@/file")
    assert parse_hub_spec("org/name@rev/a/b.pt") == ("org/name", "rev", "a/b.pt")


def test_weights_command_lists_names_licences_and_cache_state(cache, tmp_path, capsys):
    snapshot = lay_out_cache(cache, "houyuanchen/lino", {"lino.pth": b"x"})
    assert main(["weights", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert {"geounips", "vggt-1b", "lino-unips", "sdm-unips", "uni-msps"} <= set(rows)
    assert rows["lino-unips"]["cached"] == f"yes: {snapshot / 'lino.pth'}" and rows["vggt-1b"]["cached"] == "no"
    assert rows["lino-unips"]["licence"] == "MIT" and "unverified" in rows["uni-msps"]["licence"]
    assert "non-commercial" in rows["vggt-1b"]["licence"] and "Commercial" in rows["vggt-1b"]["licence"]
    assert rows["geounips"]["preset"] == "paper" and rows["vggt-1b"]["key_filter"].endswith(":filter_vggt_1b")
    assert main(["weights"]) == 0
    table = capsys.readouterr().out
    assert "| vggt-1b | facebook/VGGT-1B model.pt |" in table and "SHA-256 not recorded" in table


def test_a_known_name_loads_with_its_entry_preset_and_filter_not_by_matching_shapes(cache, tmp_path, monkeypatch):
    """Issue 35: a published file's entry ties it to an architecture (timm's tag + filter): from_pretrained builds the
    entry's preset and reads the file through the entry's key filter; no preset is matched against the file."""
    from geoprior import hub
    from geoprior.models import geounips, sidecar

    torch.manual_seed(0)
    model = GeoUniPS.from_preset("micro").eval()
    official = _bytes_of({"module." + k: v for k, v in model.state_dict().items()}, tmp_path, "ckpt.pytmodel")
    lay_out_cache(cache, "marcotam2002/geounips", {"ckpt.pytmodel": official, "other.pt": official})
    entries = tuple(replace(e, preset="micro") if e.name == "geounips" else e for e in hub.KNOWN_WEIGHTS)
    monkeypatch.setattr(hub, "KNOWN_WEIGHTS", entries)  # the paper preset's file, at micro size
    filtered = []
    official_filter = sidecar.filter_geounips_official
    monkeypatch.setattr(sidecar, "filter_geounips_official", lambda sd: filtered.append(len(sd)) or official_filter(sd))

    def no_matching(*args, **kwargs):
        raise AssertionError("a known file's preset was matched against the presets")

    matcher = geounips.match_presets
    for name in ("infer_preset", "match_presets"):
        monkeypatch.setattr(geounips, name, no_matching)
    loaded = GeoUniPS.from_pretrained("geounips")
    assert loaded.preset == "micro" and filtered == [len(model.state_dict())]
    state, expected = loaded.state_dict(), model.state_dict()
    assert all(torch.equal(state[k], expected[k]) for k in expected)
    path, entry = hub.locate_weights("marcotam2002/geounips")
    assert entry is not None and entry.name == "geounips" and path.name == "ckpt.pytmodel"
    assert hub.locate_weights("marcotam2002/geounips", filename="other.pt")[1] is None  # not the entry's file
    assert hub.locate_weights(path)[1] is None  # a local path: what it is comes from the file
    with pytest.raises(AssertionError, match="matched against the presets"):
        GeoUniPS.from_pretrained("marcotam2002/geounips", filename="other.pt")  # no entry: its preset is inferred
    # the commands' roads keep the entry: load_model passes the name on, convert writes the entry's preset
    from geoprior.checkpoint import safetensors_metadata
    from geoprior.models.pretrained import load_model

    model, source = load_model("geounips")
    assert source["preset"] == "micro" and source["checkpoint"] == str(path) and model.pretrained_path == path
    filtered.clear()
    asked: list = []  # convert builds nothing: it checks the file against the entry's preset alone, no other
    monkeypatch.setattr(geounips, "match_presets",
                        lambda sd, presets=None: asked.append(presets) or matcher(sd, presets))
    assert main(["convert", "geounips", str(tmp_path / "paper.safetensors")]) == 0 and len(filtered) == 1
    assert asked == [["micro"]]
    assert json.loads(safetensors_metadata(tmp_path / "paper.safetensors")["geoprior"]) == {"preset": "micro"}


def test_convert_checks_a_known_file_against_its_entry_preset_before_writing(cache, tmp_path, monkeypatch, capsys):
    """convert builds nothing, so a known name's preset (taken from the entry, not matched) is checked against the
    file's shapes there: a file that is not the entry's architecture fails naming the preset, and nothing is
    written (from_pretrained's strict load is that check on its road)."""
    from geoprior import hub

    torch.manual_seed(0)
    model = GeoUniPS.from_preset("micro").eval()
    official = _bytes_of({"module." + k: v for k, v in model.state_dict().items()}, tmp_path, "ckpt.pytmodel")
    lay_out_cache(cache, "marcotam2002/geounips", {"ckpt.pytmodel": official})
    entries = tuple(replace(e, preset="tiny") if e.name == "geounips" else e for e in hub.KNOWN_WEIGHTS)
    monkeypatch.setattr(hub, "KNOWN_WEIGHTS", entries)  # the entry says tiny; the file is micro
    out = tmp_path / "converted.safetensors"
    for auto in ([], ["--preset", "auto"]):
        assert main(["convert", "geounips", str(out), *auto]) == 1
        assert "does not match preset 'tiny'" in capsys.readouterr().err and not out.exists()
    entries = tuple(replace(e, preset="micro") if e.name == "geounips" else e for e in hub.KNOWN_WEIGHTS)
    monkeypatch.setattr(hub, "KNOWN_WEIGHTS", entries)
    assert main(["convert", "geounips", str(out)]) == 0 and out.is_file()


def test_every_known_entry_names_a_preset_and_a_key_filter_that_exist(cache, tmp_path):
    from geoprior.hub import KNOWN_WEIGHTS
    from geoprior.models import list_presets

    for entry in KNOWN_WEIGHTS:
        assert entry.preset is None or entry.preset in list_presets(), entry.name
        assert entry.load_key_filter().__name__.startswith("filter_"), entry.name
    assert {e.name: e.preset for e in KNOWN_WEIGHTS}["geounips"] == "paper"
    torch.manual_seed(0)
    lay_out_cache(cache, "facebook/VGGT-1B", {"model.pt": _vggt_file(GeometryBranch.from_preset("micro"), tmp_path)})
    with pytest.raises(CheckpointError, match="'vggt-1b' are not a GeoUniPS model.*GeometryBranch.from_vggt"):
        GeoUniPS.from_pretrained("vggt-1b")
