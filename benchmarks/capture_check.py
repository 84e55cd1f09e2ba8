"""The capture check on real and rendered captures: what it measures, what it flags, how long it takes.

Cases, built from DiLiGenT ball, cat and reading (``../shared/real_dev/diligent_crop``) as the issue builds them:
the clean subsets of ``geoprior predict --max-images 16 --seed S`` (S = 0, 1, 2) and all 96 images; every other
image of the seed-0 subset shifted by 3 px; 8 images whose calibrated lights lie within 10 deg of their mean
direction; the seed-0 subset at 4x exposure (clipped to full scale, 8-bit); its first 2 images; room light (0.3 x
the mean of all 96 images added to each); the subset with its first image repeated. And the demo blob (seeds 0-2).
Prints, per case, the findings and the figures the bounds read, then the time of ``geoprior check`` (reading
included) on each 96-image object.

    python benchmarks/capture_check.py [--data DIR] [--repeat 3] [--pictures docs/capture] [--timing-only]

``--pictures DIR`` also writes the pictures of docs/capture.md. Not a test: pytest never collects this folder
(tests/test_eval_capture.py builds its cases with the functions here, so both measure the same).
"""
from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

DATA = Path(__file__).resolve().parents[1] / "../shared/real_dev/diligent_crop"
OBJECTS = ("ballPNG", "catPNG", "readingPNG")
FIGURES = ("light_spread_deg", "calibrated_light_spread_deg", "shift_px_max", "clipped_fraction_max",
           "dark_fraction_max", "constant_share", "duplicate_difference_min")


def quantised(images: np.ndarray) -> np.ndarray:
    """As an 8-bit file holds them: clipped to full scale, 256 levels. [K, H, W, 3] float32."""
    return (np.rint(np.clip(images, 0, 1) * 255) / 255).astype(np.float32)


def shifted(images: np.ndarray, px: int = 3) -> np.ndarray:
    """Every other image (1, 3, 5, ...) moved ``px`` pixels to the right."""
    out = images.copy()
    out[1::2] = np.roll(out[1::2], px, axis=2)
    return out


def alike_indices(lights: np.ndarray, count: int = 8, within_deg: float = 10.0) -> np.ndarray:
    """``count`` images whose lights [K, 3] lie within ``within_deg`` of their mean direction (the first light's
    nearest neighbours that do)."""
    lights = np.asarray(lights, np.float64)
    for centre in lights:
        indices = np.argsort(-(lights @ centre))[:count]
        mean = lights[indices].mean(axis=0)
        mean /= np.linalg.norm(mean)
        if np.degrees(np.arccos(np.clip(lights[indices] @ mean, -1, 1))).max() < within_deg:
            return indices
    raise ValueError(f"no {count} lights within {within_deg} deg of one direction")


def cases(obj) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (indices into the object's images, the images) for one DiLiGenT object."""
    from geoprior.predict import select_images

    subset = select_images(obj.num_images, 16, 0)
    images = obj.images[subset]
    clean = {f"K=16 seed {s}": select_images(obj.num_images, 16, s) for s in range(3)}
    clean["all 96"] = np.arange(obj.num_images)
    out = {name: (indices, obj.images[indices]) for name, indices in clean.items()}
    out["every other shifted 3 px"] = (subset, shifted(images))
    alike = alike_indices(obj.light_dirs)
    out["8 lights within 10 deg"] = (alike, obj.images[alike])
    out["4x exposure"] = (subset, quantised(4 * images))
    out["2 images"] = (subset[:2], images[:2])
    out["room light"] = (subset, quantised(images + 0.3 * obj.images.mean(axis=0)))
    repeated = np.concatenate([subset, subset[:1]])
    out["one image twice"] = (repeated, obj.images[repeated])
    return out


def _row(name: str, case: str, check) -> str:
    figures = " | ".join("-" if check.measures.get(k) is None else f"{check.measures[k]:.3g}" for k in FIGURES)
    codes = ", ".join(f.code for f in check.findings) or "none"
    return f"| {name} | {case} | {codes} | {figures} |"


def _mark_clipped(image: np.ndarray) -> np.ndarray:
    """An RGB image in [0, 1] with clipped pixels in red, as uint8."""
    out = np.rint(np.clip(image, 0, 1) * 255).astype(np.uint8)
    out[(image >= 0.998).any(axis=2)] = (255, 0, 0)
    return out


def _strip(images: list[np.ndarray], height: int = 160) -> np.ndarray:
    tiles = [cv2.resize(im, (round(im.shape[1] * height / im.shape[0]), height), interpolation=cv2.INTER_AREA)
             for im in images]
    gap = np.full((height, 6, 3), 255, np.uint8)
    return np.concatenate([part for tile in tiles for part in (tile, gap)][:-1], axis=1)


def _pictures(folder: Path, data: Path) -> None:
    from geoprior.eval.capture import check_capture, check_folder, check_object, light_coverage_image
    from geoprior.io.objects import read_object
    from geoprior.render.blob import render_blob

    folder.mkdir(parents=True, exist_ok=True)

    def save(name: str, rgb: np.ndarray) -> None:
        cv2.imwrite(str(folder / name), np.ascontiguousarray(rgb[:, :, ::-1]))

    ball = read_object(data / "ballPNG")
    good = check_object(ball)
    alike = alike_indices(ball.light_dirs)
    bad = check_object(ball, alike)
    scene = render_blob(seed=0)
    blob = check_capture(scene.images, scene.mask, name="demo blob", calibrated=scene.light_dirs)
    save("coverage_good_bad.png", np.concatenate([light_coverage_image(c) for c in (good, bad, blob)], axis=1))
    lino = data.parent / "lino_real"
    real = [check_folder(lino / name) for name in ("basket", "key") if (lino / name).is_dir()]
    if real:
        save("coverage_lino.png", np.concatenate([light_coverage_image(c) for c in real], axis=1))
    cat = read_object(data / "catPNG")
    k = int(np.argmax(cat.images[:, cat.mask].mean(axis=(1, 2))))
    image = cat.images[k]
    room = np.clip(image + 0.3 * cat.images.mean(axis=0), 0, 1)
    save("exposure_room_light.png", _strip([_mark_clipped(image), _mark_clipped(np.clip(4 * image, 0, 1)),
                                            _mark_clipped(room)]))
    grey = cat.images[:16].mean(axis=3)
    moved = np.abs(grey[1] - np.roll(grey[0], 3, axis=1)) / max(float(grey[:2].max()), 1e-6)
    still = np.abs(grey[1] - grey[0]) / max(float(grey[:2].max()), 1e-6)
    save("motion_difference.png", _strip([cv2.applyColorMap(np.rint(255 * np.clip(3 * d, 0, 1)).astype(np.uint8),
                                                            cv2.COLORMAP_INFERNO)[:, :, ::-1]
                                          for d in (still, moved)]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--repeat", type=int, default=3, help="timing runs per object (the median is printed)")
    parser.add_argument("--pictures", type=Path, default=None, help="also write docs/capture.md's pictures here")
    parser.add_argument("--timing-only", action="store_true", help="only the timing table")
    args = parser.parse_args()
    from geoprior.eval.capture import check_capture, check_folder, check_object
    from geoprior.io.objects import read_object
    from geoprior.render.blob import render_blob

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.python_implementation()} "
          f"{platform.python_version()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"{time.strftime('%Y-%m-%d %H:%M')}, load average {os.getloadavg()[0]:.1f}")
    print("| object | case | findings | " + " | ".join(FIGURES) + " |")
    print("|---|---|---|" + "---:|" * len(FIGURES))
    for name in () if args.timing_only else OBJECTS:
        obj = read_object(args.data / name)
        for case, (indices, images) in cases(obj).items():
            names = [obj.files[i].name for i in indices]
            calibrated = obj.light_dirs[indices]
            check = check_capture(images, obj.mask, names=names, name=obj.name, calibrated=calibrated)
            print(_row(obj.name, case, check), flush=True)
    for seed in () if args.timing_only else range(3):
        scene = render_blob(seed=seed)
        print(_row("demo blob", f"seed {seed}", check_capture(scene.images, scene.mask, calibrated=scene.light_dirs)))
    print("\n| object | images | `geoprior check FOLDER` (a new process): wall s / CPU s | read + check in process: "
          "wall s / CPU s | of which reading, wall s |")
    print("|---|---:|---:|---:|---:|")
    for name in OBJECTS:
        commands, command_cpu, totals, total_cpu, reads = [], [], [], [], []
        for _ in range(args.repeat):
            before, start = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
            subprocess.run([sys.executable, "-m", "geoprior", "check", str(args.data / name)], check=False,
                           stdout=subprocess.DEVNULL)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            commands.append(time.perf_counter() - start)
            command_cpu.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
            start, cpu = time.perf_counter(), time.process_time()
            obj = read_object(args.data / name)
            reads.append(time.perf_counter() - start)
            check_object(obj)
            totals.append(time.perf_counter() - start)
            total_cpu.append(time.process_time() - cpu)
        check = check_folder(args.data / name)
        print(f"| {check.name} | {check.num_images} | {np.median(commands):.2f} / {np.median(command_cpu):.2f} | "
              f"{np.median(totals):.2f} / {np.median(total_cpu):.2f} | {np.median(reads):.2f} |", flush=True)
    if args.pictures is not None:
        _pictures(args.pictures, args.data)


if __name__ == "__main__":
    main()
