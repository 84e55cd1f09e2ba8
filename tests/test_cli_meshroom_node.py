"""Issue 36: the Meshroom node shipped in ``geoprior/meshroom`` runs as Meshroom would run it.

Meshroom builds a CommandLineNode's command by formatting ``commandLine`` with ``{<name>Value}`` for each attribute
and ``{nodeCacheFolder}`` for the node's folder (``desc.CommandLineNode`` / ``buildCommandLine`` in meshroom's
``core/desc/node.py``), with ``${VAR}`` from the plugin's ``config.json``. Meshroom is not installed here, so the
node file is read as source (AST) and its command line formatted that way, then run."""

from __future__ import annotations

import ast
import json
import re
import shlex
from pathlib import Path

import pytest
from helpers import run_cli, save_micro_checkpoint, write_sfm

import geoprior

PLUGIN = Path(geoprior.__file__).parent / "meshroom"
NODE = PLUGIN / "GeoPrior" / "GeoPriorPS.py"


def node_description() -> tuple[str, dict[str, object], dict[str, str]]:
    """(commandLine, input name -> default value, output name -> value) read from the node file's source."""
    tree = ast.parse(NODE.read_text())
    node = next(n for n in tree.body if isinstance(n, ast.ClassDef))
    fields = {t.id: stmt.value for stmt in node.body if isinstance(stmt, ast.Assign) for t in stmt.targets}
    command = ast.literal_eval(fields["commandLine"])

    def params(listing: ast.expr) -> dict[str, object]:
        found = {}
        for call in listing.elts:
            kwargs = {k.arg: ast.literal_eval(k.value) for k in call.keywords}
            found[kwargs["name"]] = kwargs["value"]
        return found

    return command, params(fields["inputs"]), params(fields["outputs"])  # type: ignore[return-value]


def test_the_node_file_is_shipped_and_names_only_real_options() -> None:
    command, inputs, outputs = node_description()
    assert (PLUGIN / "config.json").is_file()
    config = {entry["key"]: entry["value"] for entry in json.loads((PLUGIN / "config.json").read_text())}
    assert inputs["checkpoint"] == "${GEOPRIOR_CHECKPOINT}" and "GEOPRIOR_CHECKPOINT" in config
    placeholders = set(re.findall(r"\{(\w+)Value\}", command))
    assert placeholders <= set(inputs) | set(outputs), placeholders - set(inputs) - set(outputs)
    from geoprior.cli import build_parser

    predict = next(a for a in build_parser()._subparsers._group_actions[0].choices.items() if a[0] == "predict")[1]
    known = {flag for action in predict._actions for flag in action.option_strings}
    assert set(re.findall(r"(--[\w-]+)", command)) <= known


def test_the_node_runs_and_writes_what_it_declares(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    command, inputs, outputs = node_description()
    sfm = write_sfm(tmp_path / "capture", version=["1", "2", "5"],
                    intrinsic={"focalLength": "35", "principalPoint": ["0", "0"]})
    cache = tmp_path / "MeshroomCache" / "GeoPriorPS" / "abc123"
    values = {**inputs, "inputPath": str(sfm), "checkpoint": str(save_micro_checkpoint(tmp_path / "w.pytmodel")),
              "device": "cpu", "maxRes": 32, "writer": "alicevision"}
    outputs = {name: str(value).replace("{nodeCacheFolder}", str(cache)) for name, value in outputs.items()}
    line = command.format(**{f"{name}Value": value for name, value in {**values, **outputs}.items()})
    argv = shlex.split(line)
    assert argv[:2] == ["geoprior", "predict"]
    status, _, stderr = run_cli(capsys, *argv[1:], "--shading", "off", "--tile-size", "32",
                                "--pixel-samples", "2048")  # a tiny run: what the node passes, made small
    assert status == 0, stderr
    for name in ("normals", "normalsPNG", "normalsWorld"):
        for pose_id in ("1000", "1001"):
            assert Path(outputs[name].replace("<POSE_ID>", pose_id)).is_file(), (name, pose_id)
    listed = json.loads(Path(outputs["outputSfmDataNormal"]).read_text())
    assert [Path(v["path"]).name for v in listed["views"]] == ["1000_normals_w.exr", "1001_normals_w.exr"]


def test_the_nodes_choices_are_the_clis():
    """Every ChoiceParam of the node that maps to a CLI option offers exactly that option's choices (a new
    ``--shading`` mode reaches the node, or this fails)."""
    import argparse

    from geoprior.cli.common import shading_option

    tree = ast.parse(NODE.read_text())
    node = next(n for n in tree.body if isinstance(n, ast.ClassDef))
    inputs = next(stmt.value for stmt in node.body if isinstance(stmt, ast.Assign)
                  for t in stmt.targets if t.id == "inputs")
    choices = {}
    for call in inputs.elts:
        kwargs = {k.arg: k.value for k in call.keywords}
        if getattr(call.func, "attr", None) == "ChoiceParam":
            choices[ast.literal_eval(kwargs["name"])] = ast.literal_eval(kwargs["values"])
    parser = argparse.ArgumentParser()
    shading_option(parser)
    cli = next(action.choices for action in parser._actions if "--shading" in action.option_strings)
    assert choices["shading"] == list(cli)
