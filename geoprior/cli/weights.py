"""``geoprior convert``, ``info`` and ``weights``: checkpoints converted and inspected, and the known weights listed."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from geoprior.checkpoint import read_state_dict, save_safetensors
from geoprior.errors import UsageError
from geoprior.hub import KNOWN_WEIGHTS, cached_path, resolve_weights
from geoprior.models import match_presets
from geoprior.models.geounips import infer_preset, read_pretrained
from geoprior.models.sidecar import closest_preset, problem_summary, read_geounips_state_dict, settings_metadata

__all__ = ["register"]

def _cmd_convert(args: argparse.Namespace) -> int:
    dst = Path(args.output)
    if dst.suffix != ".safetensors":
        raise UsageError(f"{dst}: the output name must end in .safetensors")
    if dst.exists() and not args.overwrite:
        raise UsageError(f"{dst}: exists; pass --overwrite to replace it")
    if not dst.parent.is_dir():
        raise UsageError(f"{dst.parent}: output folder does not exist")
    found = read_pretrained(args.checkpoint, args.preset or "auto")  # from_pretrained's reading: preset, settings
    if found.known is not None and args.preset in (None, "auto"):  # the entry's preset, not matched: convert builds
        infer_preset(found.state_dict, preset=found.preset, source=str(found.path))  # nothing, so check its shapes
    # how to run the weights travels inside the new file, so a copy of it keeps it
    save_safetensors(found.state_dict, dst, metadata=settings_metadata({**found.settings, "preset": found.preset}))
    print(f"{found.path} -> {dst}: {len(found.state_dict)} tensors, preset {found.preset}")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    path = resolve_weights(args.checkpoint)
    raw = read_state_dict(path)
    count = sum(v.numel() for v in raw.values())
    dtypes = sorted({str(v.dtype).removeprefix("torch.") for v in raw.values()})
    print(f"checkpoint: {path}")
    print(f"tensors: {len(raw)}, parameters: {count:,} ({', '.join(dtypes)})")
    prefixed = sum(k.startswith("module.") for k in raw)
    if prefixed:
        print(f"format: official GeoUniPS (DataParallel 'module.' prefix on {prefixed} keys)")
    sd = read_geounips_state_dict(path)
    matches, problems = match_presets(sd)
    if matches:
        print(f"matches preset(s): {', '.join(matches)}")
        return 0
    name = closest_preset(problems)
    print(f"matches no preset; closest is {problem_summary(name, problems[name])}")
    return 1


def _cmd_weights(args: argparse.Namespace) -> int:
    rows = []
    for w in KNOWN_WEIGHTS:
        if w.repo_id is None:
            where, cached = "not on the Hub", "-"
        else:
            where = f"{w.repo_id} {w.filename}"
            found = cached_path(w.repo_id, w.filename)
            cached = f"yes: {found}" if found else "no"
        rows.append({"name": w.name, "source": where, "what": w.description, "loader": w.loader, "size": w.size,
                     "licence": w.licence, "licence_source": w.licence_source, "sha256": w.sha256,
                     "url": w.url, "preset": w.preset, "key_filter": w.key_filter, "cached": cached})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    head = ("name", "source", "size", "licence", "cached")
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(str(r[h]) for h in head) + " |")
    print()
    for r in rows:
        print(f"{r['name']}: {r['what']}; load with {r['loader']}. Licence read from: {r['licence_source']}."
              + (f" Download: {r['url']}." if r["url"] else "")
              + ("" if r["sha256"] else " SHA-256 not recorded."))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``convert``, ``info`` and ``weights`` to the ``geoprior`` command line."""
    c = subparsers.add_parser("convert", help="official checkpoint -> .safetensors (checked against the presets)")
    c.add_argument("checkpoint")
    c.add_argument("output", help="OUT.safetensors")
    c.add_argument("--preset", help="check against this preset only")
    c.add_argument("--overwrite", action="store_true")
    c.set_defaults(func=_cmd_convert)

    i = subparsers.add_parser("info", help="which preset a checkpoint matches, parameter count, key problems")
    i.add_argument("checkpoint")
    i.set_defaults(func=_cmd_info)

    w = subparsers.add_parser("weights", help="known weights: what, where, size, licence, whether cached")
    w.add_argument("--json", action="store_true", help="print the list as JSON")
    w.set_defaults(func=_cmd_weights)
