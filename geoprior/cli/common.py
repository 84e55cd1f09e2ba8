"""What the commands share: argument types, the model and shading options, devices, processes, progress, output.

Every command module (``geoprior.cli.<command>``) takes these; user errors are
:class:`~geoprior.errors.UsageError`, which :func:`geoprior.cli.main` prints in one line (exit status 1).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geoprior.distributed import Process, setup_process
from geoprior.errors import UsageError
from geoprior.eval.runner import shading_mode
from geoprior.io.atomic import atomic_write_text
from geoprior.io.lights import LightSet, read_lights
from geoprior.models import list_presets
from geoprior.models.pretrained import load_model
from geoprior.precision import PRECISIONS
from geoprior.predict import Predictor
from geoprior.surface.integrate import METHODS, Surface, integrate
from geoprior.surface.linear import ConvergenceError
from geoprior.surface.projection import Camera, OrthographicCamera, PerspectiveCamera, check_focal, read_intrinsics

__all__ = ["DTYPES", "GATHER_TIMEOUT", "add_surface_options", "camera_from_args", "failure_summary", "int_list",
           "integrate_with_progress", "k_list", "lights_of", "lights_option", "lights_setting", "make_predictor",
           "model_options", "positive_int", "prepare_output", "progress", "resolve_device", "shading_mode_of",
           "shading_option", "start_processes", "write_text_atomic"]


DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16, "float64": torch.float64}


#: Collective timeout under torchrun: ranks meet once, after all their objects, so a rank may wait for hours.
GATHER_TIMEOUT = timedelta(days=7)


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer (>= 1), got {value}")
    return value


def int_list(text: str) -> list[int]:
    """argparse type: "0,1,2" -> [0, 1, 2] (at least one)."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected at least one integer (e.g. 0,1,2), got {text!r}")
    return values


def k_list(text: str) -> list[int | None]:
    """"1,4,16,all" -> [1, 4, 16, None]."""
    out: list[int | None] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if part.lower() == "all":
            out.append(None)
            continue
        out.append(positive_int(part))
    if not out:
        raise argparse.ArgumentTypeError("expected K values like 1,4,16,all")
    return out


def resolve_device(device: str) -> torch.device:
    """``--device``: "auto" (CUDA, else MPS, else CPU) or a device this machine has; UsageError otherwise."""
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        mps = getattr(torch.backends, "mps", None)
        return torch.device("mps" if mps is not None and mps.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError as err:
        raise UsageError(f"--device {device!r}: {err}") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"--device {device}: CUDA is not available on this machine")
    if resolved.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise UsageError(f"--device {device}: Apple MPS is not available on this machine")
    return resolved


def make_predictor(args: argparse.Namespace, device: torch.device) -> tuple[Predictor, dict[str, Any]]:
    """The model of the model options on ``device``, wrapped in a Predictor, and where its weights came from."""
    model, source = load_model(args.checkpoint, args.preset, random_weights=args.random_weights, seed=args.seed[0]
                               if isinstance(args.seed, list) else args.seed)
    if source["random_weights"]:
        message = (f"WARNING: using RANDOM weights (preset {source['preset']!r}); the normals are meaningless. "
                   "Pass --checkpoint for real results.")
        print("!" * 80 + "\n" + message + "\n" + "!" * 80, file=sys.stderr)
    model = model.to(device=device, dtype=DTYPES[args.dtype])
    predictor = Predictor(model, precision=args.precision, max_res=args.max_res, tile_size=args.tile_size,
                          scalable=args.scalable, pixel_samples=args.pixel_samples)
    return predictor, source


def prepare_output(out: Path) -> Path:
    """Create ``out`` if needed and check that files can be created in it."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: output path exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = Path(tempfile.mkdtemp(dir=out, prefix=".geoprior-write-test-"))
        probe.rmdir()
    except OSError as err:
        raise UsageError(f"{out}: output folder is not writable ({err.strerror or err})") from None
    return out


def shading_mode_of(args: argparse.Namespace) -> str:
    """The uncalibrated stage's mode from ``--shading`` / ``--refine-shading`` and ``--lights``
    (:func:`shading_mode`)."""
    return shading_mode(getattr(args, "method", "geounips"), args.shading, getattr(args, "refine_shading", False),
                        calibrated=getattr(args, "lights", None) is not None)


def progress(iterable, total: int, desc: str, proc: Process):
    """A progress bar on stderr over ``iterable`` on rank 0 (the iterable itself elsewhere)."""
    if not proc.is_main:  # one bar per job: rank 0 shows its share
        return iterable
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dependency, but progress bars are never essential
        return iterable
    return tqdm(iterable, total=total, desc=desc, unit="run", disable=None, file=sys.stderr, leave=False)


def failure_summary(command: str, failures: Sequence[tuple[str, str]], total: int, unit: str) -> None:
    """Print which objects failed and why; the last line alone still names the first reason."""
    if len(failures) > 1:
        print(f"geoprior {command}: failed {unit}(s):", file=sys.stderr)
        for name, reason in failures:
            print(f"  {name}: {reason}", file=sys.stderr)
    names = ", ".join(dict.fromkeys(name for name, _ in failures))
    first_name, first_reason = failures[0]
    print(f"geoprior {command}: {len(failures)} of {total} {unit}(s) failed: {names} "
          f"(first: {first_name}: {first_reason})", file=sys.stderr)


def start_processes(args: argparse.Namespace) -> Process:
    """This process of a torchrun job (or the only one): its device, and a gloo group when WORLD_SIZE > 1
    (ranks only exchange small records, so no GPU collectives are needed)."""
    try:
        return setup_process(resolve_device(args.device), backend="gloo", timeout=GATHER_TIMEOUT)
    except RuntimeError as err:
        raise UsageError(str(err)) from None


def write_text_atomic(path: Path, text: str, overwrite: bool) -> None:
    """:func:`~geoprior.io.atomic.atomic_write_text`, an existing file or missing folder being a UsageError."""
    try:
        atomic_write_text(path, text, overwrite=overwrite)
    except (FileExistsError, FileNotFoundError) as err:
        raise UsageError(str(err)) from None


def model_options(parser: argparse.ArgumentParser, *, multi_seed: bool) -> None:
    """The model group: checkpoint, preset, device, dtype, precision, sizes, protocol, seed(s)."""
    group = parser.add_argument_group("model")
    group.add_argument("--checkpoint", help="official ckpt.pytmodel, a .safetensors from 'geoprior convert', a folder, "
                       "or a Hub name ('geounips', 'org/name[@rev]', 'hf://org/name/file'; see 'geoprior weights')")
    group.add_argument("--preset", help=f"model preset ({', '.join(list_presets())}); default: from the checkpoint")
    group.add_argument("--random-weights", action="store_true",
                       help="no checkpoint: fresh random weights of --preset (smoke tests only; meaningless normals)")
    group.add_argument("--device", default="auto",
                       help="cpu, cuda, cuda:1, mps, ... (default: cuda, else mps, else cpu)")
    group.add_argument("--dtype", choices=sorted(DTYPES), default="float32",
                       help="cast the whole model to this dtype (float32 keeps --precision in charge)")
    group.add_argument("--precision", choices=("auto",) + PRECISIONS, default="auto",
                       help="bf16 autocast policy: mixed = encoder branches in bf16, bf16 = also the decoder's "
                            "attention; auto (default) = mixed on bf16-capable GPUs/CPUs, fp32 elsewhere")
    group.add_argument("--max-res", type=positive_int, default=None,
                       help="cap of the working resolution (default 512, or the checkpoint's own setting)")
    group.add_argument("--tile-size", type=positive_int, default=None,
                       help="working-size step and scalable tile (default: official 512, or the checkpoint's own)")
    group.add_argument("--pixel-samples", type=positive_int, default=None,
                       help="decoder chunk size (default: official 10000, or the checkpoint's own)")
    group.add_argument("--scalable", action=argparse.BooleanOptionalAction, default=None,
                       help="polyphase tiles: network memory independent of size (default: the model's sidecar)")
    group.add_argument("--protocol", choices=("auto", "mask", "gt_valid"), default="auto",
                       help="MAE pixels: mask.png ('mask'), non-zero GT ('gt_valid'); auto: mask if present")
    if multi_seed:
        group.add_argument("--seed", type=int_list, default=[0], help="comma-separated seeds (default 0)")
    else:
        group.add_argument("--seed", type=int, default=0, help="image subset and decoder seed (default 0)")


def shading_option(parser: argparse.ArgumentParser) -> None:
    """``--shading auto|on|detail|off``."""
    parser.add_argument("--shading", choices=("auto", "on", "detail", "off"), default=None,
                        help="uncalibrated photometric stereo on the network's normals, with no light information "
                             "(6+ images): auto (default) keeps its normals where the fit says the images support "
                             "it (one distant light per image), on always, detail the network's frame with the "
                             "fit's fine detail wherever something is fitted (unchecked: for looking at), off never; "
                             "result.json says what ran and why; albedo.png is written when it applied (see "
                             "docs/demo_model.md)")



def lights_option(parser: argparse.ArgumentParser) -> None:
    """``--lights FILE|object``."""
    parser.add_argument("--lights", metavar="FILE|object", default=None,
                        help="calibrated lights: an RTI .lp, AliceVision's lights .json or DiLiGenT's "
                             "light_directions.txt (with light_intensities.txt beside it), matched to the images by "
                             "file name (.lp, named JSON lights) or by order; 'object': each object folder's own "
                             "DiLiGenT light files. The shading stage then runs calibrated (the network's normals "
                             "where the images cannot decide); --method woodham uses them for least squares")


def lights_of(args: argparse.Namespace) -> LightSet | str | None:
    """``--lights`` read once before any object runs: a :class:`LightSet`, "object" or None; UsageError when the
    file cannot be read."""
    value = getattr(args, "lights", None)
    if value is None or value == "object":
        return value
    try:
        return read_lights(value)
    except (OSError, ValueError) as err:
        raise UsageError(f"--lights {value}: {err}") from None


def lights_setting(lights: LightSet | str | None) -> dict[str, Any]:
    """The settings key of a result made with ``lights`` (its identity): ``{"lights": "object"}`` or the files'
    format and content hashes; none without lights, so results made without them keep their identity."""
    if lights is None:
        return {}
    return {"lights": lights.identity() if isinstance(lights, LightSet) else lights}


# ------------------------------------------------ surface options (integrate, predict --surface)


def add_surface_options(parser: argparse.ArgumentParser, *, method_flag: str = "--method") -> None:
    """--intrinsics K.txt | --focal PX, the method, --k, --max-iter, --tol, --obj."""
    group = parser.add_argument_group("surface")
    camera = group.add_mutually_exclusive_group()
    camera.add_argument("--intrinsics", help="3 x 3 intrinsics matrix (text, pixels): perspective camera")
    camera.add_argument("--focal", type=float, help="focal length in pixels, principal point at the image centre")
    group.add_argument(method_flag, dest="surface_method", choices=METHODS, default="bini",
                       help="bini: bilateral (keeps discontinuities); poisson: masked least squares; fft: DCT "
                            "(fastest, exact on a full rectangle). Default bini")
    group.add_argument("--k", type=float, default=2.0, help="bilateral stiffness (default 2)")
    group.add_argument("--scheme", choices=("geoprior", "paper", "sharp"), default="geoprior",
                       help="bilateral scheme: geoprior (default: the paper's iterations, then edge normals on "
                            "smooth edges), paper (as published), sharp (tuned on renders; loses on real normals)")
    group.add_argument("--max-iter", type=int, default=150, help="bilateral iteration cap (default 150)")
    group.add_argument("--tol", type=float, default=1e-4, help="bilateral stop: relative energy change (1e-4)")
    group.add_argument("--obj", action="store_true", help="also write mesh.obj")


def camera_from_args(args: argparse.Namespace, shape: tuple[int, int]) -> Camera:
    """The camera the options describe (orthographic when neither --intrinsics nor --focal is given)."""
    if getattr(args, "intrinsics", None):
        return read_intrinsics(args.intrinsics)
    if getattr(args, "focal", None) is not None:
        return PerspectiveCamera.from_focal(check_focal(args.focal), shape)
    return OrthographicCamera()


def integrate_with_progress(normals: np.ndarray, mask: np.ndarray | None, camera: Camera, args: argparse.Namespace,
                            *, source: str, mask_source: str = "mask", back_facing: str = "error") -> Surface:
    """:func:`integrate` with a progress bar on stderr for the bilateral iterations."""
    from tqdm import tqdm

    bar = tqdm(total=args.max_iter, desc=f"integrate {Path(source).name}", unit="it", disable=None,
               file=sys.stderr, leave=False) if args.surface_method == "bini" else None

    def step(iteration: int, energy: float) -> None:
        if bar is not None:
            bar.update(iteration - bar.n)
            bar.set_postfix(energy=f"{energy:.4g}")

    try:
        return integrate(normals, mask, camera, args.surface_method, k=args.k, scheme=args.scheme,
                         max_iter=args.max_iter, tol=args.tol, back_facing=back_facing,  # type: ignore[arg-type]
                         callback=step, source=source, mask_source=mask_source)
    except ConvergenceError as err:
        raise ValueError(f"{source}: {err}") from None
    finally:
        if bar is not None:
            bar.close()
