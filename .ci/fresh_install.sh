#!/usr/bin/env bash
# The README's first command on a fresh machine (issue 37): a new virtual environment (no system packages), the
# package installed exactly as the README says (no extras), the main job on its embedded default (a 64² scene to
# keep it short), then the README's other core-install promises: --help, predict, check, eval, report and integrate run,
# and an optional feature without its extra (render) is a message naming the extra. Fails when a module on the
# default path imports a package that the core dependencies do not install.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
start=$SECONDS
python -m venv "$work/venv"
# shellcheck disable=SC1091
source "$work/venv/bin/activate"
cd "$root"
python -m pip install -q -e .            # the README's first command, first half
cd "$work"
geoprior demo -o geoprior_demo --size 64  # ... and second half, on a smaller scene
test -s geoprior_demo/summary.png
geoprior --help >/dev/null
geoprior predict geoprior_demo/scene -o results
test -s results/blobPNG/normal.png
geoprior check geoprior_demo/scene >/dev/null  # exits 1 on a finding: the demo blob has none
geoprior eval geoprior_demo/scene --method geounips --json eval.json
geoprior report results -o report.html
geoprior integrate results/blobPNG/normal.png -o surface --mask results/blobPNG/mask.png
test -s surface/mesh.ply
if geoprior render scenes --scenes 1 --size 16 2>render.err; then
  echo "geoprior render ran without mitsuba on the core install" >&2; exit 1
fi
grep -q "pip install 'geoprior\[render\]'" render.err || { cat render.err >&2; exit 1; }
echo "core install: README's first command and predict/check/eval/report/integrate passed in $((SECONDS - start)) s"
