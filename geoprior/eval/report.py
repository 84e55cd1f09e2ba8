"""The HTML report over a ``predict`` or ``eval`` output (``geoprior report RESULTS -o report.html``), one file.

The page needs no network and no script: every image is inlined as a ``data:`` URI. ``predict`` folders
(RESULTS/<object>/result.json): a table (MAE, images used, time, frame, layout) and per object the capture
check's findings, the input preview, the normal map, the error maps with their colour bars, the albedo and the
surface preview / depth where present.
``eval`` outputs (a ``--json`` summary or a ``--records`` folder of <object>.json): the table object x K and,
when several K were run, the MAE-versus-K curve (inline SVG).

What a page shows is what the results hold, and nothing else: a picture is embedded only if its result.json lists
it and it resolves (links followed) inside the results folder; one that is listed but missing, unreadable or
outside is a warning and a placeholder. A result.json that is not a JSON object listing its outputs is an error
naming it, and every value from a file is escaped.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geoprior.io.atomic import atomic_write_text

__all__ = ["build_report", "write_report"]

_logger = logging.getLogger(__name__)

#: Error maps of ``predict`` and the range of their colour bars (degrees); see geoprior.io.images.write_error_map.
ERROR_MAPS = {"error.png": 90.0, "error30.png": 30.0}

_STYLE = """body{font-family:system-ui,sans-serif;margin:24px;background:#fafafa;color:#222}
table{border-collapse:collapse;margin:12px 0}td,th{border:1px solid #ccc;padding:4px 10px;text-align:right}
th{background:#eee}td:first-child,th:first-child{text-align:left}
.object{background:#fff;border:1px solid #ddd;margin:16px 0;padding:12px}
figure{display:inline-block;margin:6px;vertical-align:top;text-align:center}
figure img{max-width:256px;max-height:256px;image-rendering:pixelated;border:1px solid #ccc;background:#000}
figure img.bar{height:14px;width:256px;max-height:none}figcaption{font-size:13px}
.bar-labels{display:flex;justify-content:space-between;font-size:12px;width:256px}
.missing{width:256px;height:96px;border:1px dashed #c33;color:#c33;display:flex;align-items:center;
justify-content:center;font-size:13px;padding:4px;box-sizing:border-box;overflow-wrap:anywhere}"""


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


class _Picture:
    """A picture a result lists: its data URI, or why it is not shown (then a placeholder stands in)."""

    def __init__(self, uri: str | None, problem: str | None = None) -> None:
        self.uri, self.problem = uri, problem


def _picture(root: Path, folder: Path, name: str) -> _Picture:
    """The PNG ``name`` of ``folder``'s result as a data URI, if it resolves inside ``root`` (links followed)
    and decodes; otherwise a warning and the reason."""
    path = folder / name
    resolved = path.resolve()
    if not resolved.is_relative_to(root.resolve()):
        problem = f"not shown: {name} lies outside the results folder"
    else:
        try:
            data = resolved.read_bytes()
        except FileNotFoundError:
            problem = f"missing: {name}"
        except OSError as err:
            problem = f"unreadable: {name} ({err.strerror or err})"
        else:
            whole = data[:8] == _PNG_SIGNATURE and data[-8:] == _PNG_END  # a cut file lacks its end chunk
            decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if whole else None
            if decoded is not None:
                return _Picture(_data_uri(data))
            problem = f"unreadable: {name} (not a whole PNG file)"
    _logger.warning("%s: %s; the report shows a placeholder", path, problem)
    return _Picture(None, problem)


def colour_bar(colormap: int = cv2.COLORMAP_JET, width: int = 256, height: int = 14) -> bytes:
    """PNG bytes of the colour bar of ``colormap``, low end on the left (as write_error_map maps 0 deg)."""
    levels = np.tile(np.rint(np.linspace(0, 255, width)).astype(np.uint8), (height, 1))
    ok, encoded = cv2.imencode(".png", cv2.applyColorMap(levels, colormap))
    if not ok:
        raise ValueError("OpenCV could not encode the colour bar")
    return encoded.tobytes()


def _figure(picture: _Picture, caption: str, extra: str = "") -> str:
    if picture.uri is None:  # a placeholder saying what is missing, and no colour bar for it
        return (f'<figure><div class="missing">{html.escape(picture.problem or "missing")}</div><figcaption>'
                f"{html.escape(caption)}</figcaption></figure>")
    return (f'<figure><img src="{picture.uri}" alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}'
            f"</figcaption>{extra}</figure>")


def _error_figure(picture: _Picture, name: str, vmax: float, bar: str) -> str:
    labels = f'<div class="bar-labels"><span>0&deg;</span><span>{vmax:g}&deg;</span></div>'
    return _figure(picture, f"angular error ({name}, 0-{vmax:g} deg)",
                   f'<img class="bar" src="{bar}" alt="colour bar 0-{vmax:g} deg">{labels}')


def _table(head: list[str], rows: list[list[Any]]) -> str:
    def cell(value: Any) -> str:
        if isinstance(value, float):
            return "-" if math.isnan(value) else f"{value:.2f}"
        return html.escape("-" if value is None else str(value))

    lines = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    lines += ["<tr>" + "".join(f"<td>{cell(v)}</td>" for v in row) + "</tr>" for row in rows]
    return "\n".join(lines) + "</table>"


def _normal_file(record: dict) -> str | None:
    """The normal-map PNG among the outputs of a result.json (any layout)."""
    for name in record["outputs"]:
        if name.endswith(".png") and "normal" in name:
            return name
    return None


def _read_result(path: Path) -> dict[str, Any]:
    """A result.json: a JSON object whose ``outputs`` is a list of file names; ValueError naming it otherwise."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable result.json ({err})") from None
    if not isinstance(record, dict):
        raise ValueError(f"{path}: not a geoprior result (a JSON object), but a JSON {type(record).__name__}")
    outputs = record.get("outputs", [])
    if not isinstance(outputs, list) or not all(isinstance(name, str) for name in outputs):
        raise ValueError(f"{path}: \"outputs\" must be a list of file names, got {outputs!r:.80}")
    return {**record, "outputs": outputs}


def _predict_section(root: Path, folder: Path, record: dict, bar: str) -> str:
    name = str(record.get("object", folder.name))
    listed = record["outputs"]
    figures = []
    for caption, file_name in (("inputs", "inputs.png"), ("normal map", _normal_file(record))):
        if file_name in listed:
            figures.append(_figure(_picture(root, folder, file_name), caption))
    for file_name, vmax in ERROR_MAPS.items():
        if file_name in listed:
            figures.append(_error_figure(_picture(root, folder, file_name), file_name, vmax, bar))
    for caption, file_name in (("albedo", "albedo.png"), ("albedo", f"{name}_albedo.png"),
                               ("surface preview", "preview.png"), ("depth (16-bit, near = bright)", "depth.png")):
        if file_name in listed:
            figures.append(_figure(_picture(root, folder, file_name), caption))
    return (f'<div class="object"><h2>{html.escape(name)}</h2>\n' + _findings(record) + "\n".join(figures)
            + "</div>")


def _findings(record: dict) -> str:
    """The capture check's findings of a result.json (``capture_findings``; nothing for an older result)."""
    findings = record.get("capture_findings")
    if not isinstance(findings, list):
        return ""
    findings = [f for f in findings if isinstance(f, dict)]
    if not findings:
        return '<p class="findings">capture check: no findings</p>\n'
    def images(finding: dict) -> str:
        names = finding.get("images")
        return f" [{html.escape(', '.join(map(str, names[:12])))}]" if isinstance(names, list) and names else ""

    items = "".join(f"<li><b>{html.escape(str(f.get('code')))}</b>: {html.escape(str(f.get('message')))}"
                    f"{images(f)}; {html.escape(str(f.get('advice')))}</li>" for f in findings)
    return f'<p class="findings">capture check (docs/capture.md):</p><ul class="findings">{items}</ul>\n'


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _predict_report(root: Path, folders: list[Path]) -> tuple[str, int]:
    records = [(f, _read_result(f / "result.json")) for f in folders]
    head = ["object", "MAE (deg)", "images", "time (s)", "frame", "layout", "input"]
    rows = [[r.get("object", f.name), r.get("mae_deg"), r.get("num_images"), r.get("time_s"), r.get("frame"),
             r.get("layout"), r.get("input")] for f, r in records]
    maes = [r["mae_deg"] for _, r in records if _number(r.get("mae_deg"))]
    mean = f"<p>mean MAE over {len(maes)} object(s): {sum(maes) / len(maes):.2f} deg</p>" if maes else ""
    bar = _data_uri(colour_bar())
    body = _table(head, rows) + mean + "\n".join(_predict_section(root, f, r, bar) for f, r in records)
    return body, len(records)


def _k_value(label: str) -> float:
    value = label.removeprefix("K=")
    return math.inf if value == "all" else float(value)


def _eval_runs(root: Path) -> list[dict]:
    """Every run of an eval output: a --json summary (file or files in the folder) or --records files."""
    files = [root] if root.is_file() else sorted(root.glob("*.json"))
    runs: list[dict] = []
    for path in files:
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            if root.is_file():
                raise ValueError(f"{path}: not a readable eval output ({err})") from None
            _logger.warning("%s: not readable JSON (%s); left out of the report", path, err)
            continue
        found: list[Any] = []
        if isinstance(data, dict) and isinstance(data.get("objects"), dict):
            found = [run for obj in data["objects"].values() if isinstance(obj, dict)
                     for run in (obj.get("runs") if isinstance(obj.get("runs"), list) else [])]
        elif isinstance(data, dict) and isinstance(data.get("runs"), list):
            found = data["runs"]
        good = [r for r in found if isinstance(r, dict) and "name" in r
                and (r.get("k") is None and "k" in r or _number(r.get("k")))]
        if len(good) < len(found):
            _logger.warning("%s: %d run(s) without a name and a number K left out of the report", path,
                            len(found) - len(good))
        runs += good
    return runs


def _curve_svg(means: dict[str, float]) -> str:
    """Inline SVG of mean MAE versus K (x: K in file order, log-spaced labels; y: degrees)."""
    labels = sorted(means, key=_k_value)
    width, height, pad = 480, 260, 44
    top = max(means.values()) * 1.1 or 1.0
    xs = [pad + i * (width - 2 * pad) / max(len(labels) - 1, 1) for i in range(len(labels))]
    ys = [height - pad - means[k] / top * (height - 2 * pad) for k in labels]
    points = " ".join(f"{x:.1f},{y:.1f}" for x, y in zip(xs, ys))
    ticks = "".join(f'<text x="{x:.1f}" y="{height - pad + 18}" text-anchor="middle" font-size="12">'
                    f"{html.escape(k)}</text><circle cx=\"{x:.1f}\" cy=\"{y:.1f}\" r=\"4\" fill=\"#c33\"/>"
                    f'<text x="{x:.1f}" y="{y - 8:.1f}" text-anchor="middle" font-size="11">{means[k]:.2f}</text>'
                    for k, x, y in zip(labels, xs, ys))
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
            f'aria-label="mean MAE versus K"><rect width="{width}" height="{height}" fill="#fff" stroke="#ccc"/>'
            f'<line x1="{pad}" y1="{height - pad}" x2="{width - pad}" y2="{height - pad}" stroke="#333"/>'
            f'<line x1="{pad}" y1="{pad}" x2="{pad}" y2="{height - pad}" stroke="#333"/>'
            f'<text x="12" y="{pad - 12}" font-size="12">MAE (deg)</text>'
            f'<polyline points="{points}" fill="none" stroke="#c33" stroke-width="2"/>{ticks}</svg>')


def _eval_report(runs: list[dict]) -> tuple[str, int]:
    by_object: dict[str, dict[str, list[float]]] = {}
    for run in runs:
        label = f"K={'all' if run['k'] is None else run['k']}"
        cell = by_object.setdefault(str(run["name"]), {}).setdefault(label, [])
        if _number(run.get("mae")):
            cell.append(float(run["mae"]))
    labels = sorted({label for row in by_object.values() for label in row}, key=_k_value)
    rows, means = [], {}
    for name in sorted(by_object):
        cells = by_object[name]
        rows.append([name] + [sum(cells[k]) / len(cells[k]) if cells.get(k) else None for k in labels])
    for i, label in enumerate(labels):
        values = [row[i + 1] for row in rows if row[i + 1] is not None]
        if values:
            means[label] = sum(values) / len(values)
    rows.append(["mean"] + [means.get(label) for label in labels])
    methods = sorted({str(run.get("method")) for run in runs})
    body = f"<p>method: {html.escape(', '.join(methods))}</p>" + _table(["object"] + labels, rows)
    if len(means) > 1:
        body += "<h2>MAE versus K</h2>" + _curve_svg(means)
    return body, len(by_object)


def build_report(results: str | Path) -> str:
    """The HTML page (a string) over a ``predict`` output folder or an ``eval`` summary / records folder.
    Raises FileNotFoundError or ValueError when ``results`` holds neither."""
    root = Path(results)
    if not root.exists():
        raise FileNotFoundError(f"{root}: no such folder or file")
    folders = sorted(p for p in root.iterdir() if (p / "result.json").is_file()) if root.is_dir() else []
    if root.is_dir() and (root / "result.json").is_file():
        folders = [root]
    if folders:
        body, count = _predict_report(root, folders)
        kind = "predict"
    else:
        runs = _eval_runs(root)
        if not runs:
            raise ValueError(f"{root}: neither a predict output (<object>/result.json) nor an eval output (--json "
                             "summary or --records folder)")
        body, count = _eval_report(runs)
        kind = "eval"
    title = f"geoprior {kind} report: {root.name or root.resolve().name} ({count} object(s))"
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><link rel=\"icon\" href=\"data:,\">"
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head>\n<body><h1>{html.escape(title)}</h1>\n"
            f"{body}\n</body></html>\n")


def write_report(results: str | Path, output: str | Path, *, overwrite: bool = False) -> Path:
    """Write :func:`build_report` to ``output`` (atomic; an existing file only with ``overwrite``)."""
    return atomic_write_text(output, build_report(results), overwrite=overwrite)
