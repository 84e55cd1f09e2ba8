#!/usr/bin/env bash
# The demo-model recipe (docs/demo_model.md): render data, pretrain a small geometry backbone, train the three
# Table-4 ablations with one budget, evaluate at K = 1, 2, 4, 8, 16.
#
#   examples/demo_recipe.sh [STAGE ...]
#
# Stages: render, pretrain, light, random, prior, eval, ship; "train" runs (pretrain, then prior) beside light and random,
# three single-threaded processes at once; the default is: render train eval ("ship" copies the pretrained-prior
# model into geoprior/weights/ only when the table shows it beats every other row at every K).
# After STEPS=1600 of light, random and prior: "capture" renders capture-like scenes (one object, directional/point
# lights), "capture_prior" continues the prior run on them beside the first data (to CAPTURE_STEPS, in a copy), and
# "eval_capture" scores every run and calibrated least squares on the capture-like held-out scenes.
# For real photographs (docs/demo_model.md, "Fine-tuned for the field"): "field_data" renders scenes lit like DiLiGenT
# (geoprior render --capture), "field" fine-tunes the shipped model on them beside the first data (to FIELD_STEPS, one
# process of THREADS threads), "eval_field" scores it against the shipped model on the held-out renders and on the
# real captures (benchmarks/real_dev.py; REAL_DEV: the diligent_crop folder).
#
# Every stage is resumable: rerunning the same command skips complete scenes and continues each training run from
# its last checkpoint (a finished run only rewrites its final files; a larger STEPS continues it further). Outputs
# go under $RUNS (default ./demo_runs, git-ignored). Environment: PY (python, default: python on PATH), RUNS,
# STEPS (PS steps of each ablation), PRE_STEPS (geometry pretraining steps), THREADS (torch threads per process:
# 1 by default, since on a loaded 2-core machine two OpenMP threads per process ran 10x slower than one),
# TRAIN_SCENES / TEST_SCENES (per camera type), KS (the image counts the tables score, default 1,2,4,8,16),
# ESTIMATE (0: skip each training run's memory estimate before its first step; default 1); for the field stages
# FIELD_STEPS (750), FIELD_SIZE (128: the side of the capture scenes and of the fine-tune's crops), FIELD_SCENES
# (128 per camera type), CROPS_STEPS (500, field_crops) and REAL_DEV.
set -euo pipefail

PY=${PY:-python}
RUNS=${RUNS:-demo_runs}
STEPS=${STEPS:-800}
PRE_STEPS=${PRE_STEPS:-3000}
CAPTURE_STEPS=${CAPTURE_STEPS:-2400}
FIELD_STEPS=${FIELD_STEPS:-750}
FIELD_SIZE=${FIELD_SIZE:-128}
FIELD_SCENES=${FIELD_SCENES:-128}
CROPS_STEPS=${CROPS_STEPS:-500}
THREADS=${THREADS:-1}
TRAIN_SCENES=${TRAIN_SCENES:-128}
TEST_SCENES=${TEST_SCENES:-20}
KS=${KS:-1,2,4,8,16}
ESTIMATE=${ESTIMATE:-1}
NO_ESTIMATE=()
if [ "$ESTIMATE" = 0 ]; then NO_ESTIMATE=(--no-estimate); fi
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$THREADS}
RUN="nice -n 19 $PY -m geoprior"
REPO=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$RUNS/logs"
stages=("$@")
[ ${#stages[@]} -eq 0 ] && stages=(render train eval)

render_pairs() {  # NAME TRAIN_SEED TEST_SEED ARGS...: train_NAME{persp,ortho} (seeds TRAIN_SEED, +1; 8 images), then
  # test_NAME{persp,ortho} (TEST_SEED, +1; 16 images); each pair side by side (two single-threaded Mitsuba processes)
  local name=$1 train=$2 test=$3
  shift 3
  $RUN render "$RUNS/data/train_${name}persp" --scenes "$TRAIN_SCENES" --seed "$train" --images 8 "$@" &
  $RUN render "$RUNS/data/train_${name}ortho" --scenes "$TRAIN_SCENES" --seed $((train + 1)) --images 8 --orthographic "$@"
  wait %1
  $RUN render "$RUNS/data/test_${name}persp" --scenes "$TEST_SCENES" --seed "$test" --images 16 "$@" &
  $RUN render "$RUNS/data/test_${name}ortho" --scenes "$TEST_SCENES" --seed $((test + 1)) --images 16 --orthographic "$@"
  wait %1
}

COMMON=(--size 64 --spp 16 --variant scalar_rgb --sensor)
# 2 x TRAIN_SCENES training scenes (perspective seed 0, orthographic seed 1) + held-out seeds 1000/1001
render() { render_pairs "" 0 1000 "${COMMON[@]}"; }

capture() {  # like a capture in a dark room: one object, one directional or point light per image (seeds 2/3, held
  # out 1002/1003), and held-out test_dir_ortho (seed 1004): directional only, so least squares can be given its lights
  render_pairs cap_ 2 1002 --lighting directional,point --max-objects 1 "${COMMON[@]}"
  $RUN render "$RUNS/data/test_dir_ortho" --scenes "$TEST_SCENES" --seed 1004 --images 16 --orthographic \
    --lighting directional --max-objects 1 "${COMMON[@]}"
}

field_data() {  # capture scenes to train on: FIELD_SCENES perspective + as many orthographic (seeds 20/21, 10 images,
  # FIELD_SIZE²), TEST_SCENES + TEST_SCENES held out (1010/1011, 16 images, 64²); then the first data (render;
  # complete scenes are skipped)
  local big=(--size "$FIELD_SIZE" --spp 16 --variant scalar_rgb --sensor)
  $RUN render "$RUNS/data/train_fieldpersp" --scenes "$FIELD_SCENES" --seed 20 --images 10 --capture "${big[@]}" &
  $RUN render "$RUNS/data/train_fieldortho" --scenes "$FIELD_SCENES" --seed 21 --images 10 --capture --orthographic \
    "${big[@]}"
  wait %1
  $RUN render "$RUNS/data/test_fieldpersp" --scenes "$TEST_SCENES" --seed 1010 --images 16 --capture "${COMMON[@]}" &
  $RUN render "$RUNS/data/test_fieldortho" --scenes "$TEST_SCENES" --seed 1011 --images 16 --capture --orthographic \
    "${COMMON[@]}"
  wait %1
  render
}

DATA=(--data "$RUNS/data/train_persp" --data "$RUNS/data/train_ortho")
FIELD_DATA=(--data "$RUNS/data/train_fieldpersp" --data "$RUNS/data/train_fieldortho")
CAPTURE_DATA=(--data "$RUNS/data/train_cap_persp" --data "$RUNS/data/train_cap_ortho")
# One PS budget for all three ablations (same data, steps, batch, pixels, schedule, seed).
PS=(--steps "$STEPS" --batch-size 4 --image-size 64 --pixel-samples 512 --lr 4e-4 --decay-every 8 --lr-decay 0.8
    --warmup-epochs 1 --num-images 1-8 --val-every 250 --ckpt-every 50 --max-val-scenes 8 --workers 0
    --threads "$THREADS" --seed 0 --no-progress --resume ${NO_ESTIMATE[@]+"${NO_ESTIMATE[@]}"})

pretrain() {  # geometry task: depth + normals from 1-4 images under uncontrolled light; backbone saved VGGT-style
  $RUN train --task geometry "${DATA[@]}" --preset demo --out "$RUNS/pretrain" --steps "$PRE_STEPS" \
    --batch-size 8 --image-size 64 --num-images 1-4 --lr 1e-3 --decay-every 8 --lr-decay 0.8 --warmup-epochs 1 \
    --val-every 250 --ckpt-every 50 --max-val-scenes 8 --workers 0 --threads "$THREADS" --seed 0 --no-progress \
    --resume ${NO_ESTIMATE[@]+"${NO_ESTIMATE[@]}"}
}

light() { $RUN train "${DATA[@]}" --preset demo_light_only --out "$RUNS/light_only" "${PS[@]}"; }
random() { $RUN train "${DATA[@]}" --preset demo --out "$RUNS/dual_random" "${PS[@]}"; }
prior() {  # the pretrained backbone, frozen; the geometry projector starts from the pretrained one and trains
  $RUN train "${DATA[@]}" --preset demo --out "$RUNS/dual_prior" --init "$RUNS/pretrain/backbone.safetensors" \
    --init-projector "${PS[@]}"
}

capture_prior() {  # the finished prior run, continued in a copy on twice the scenes: decaying every 4 epochs, not 8,
  # keeps its learning rate per step (the copy's earlier final weights are kept as model_step{N}.safetensors)
  [ -f "$RUNS/dual_prior/model.safetensors" ] || { echo "capture_prior: run prior to its end first" >&2; return 1; }
  [ -d "$RUNS/dual_prior_capture" ] || cp -r "$RUNS/dual_prior" "$RUNS/dual_prior_capture"
  $RUN train "${DATA[@]}" "${CAPTURE_DATA[@]}" --preset demo --out "$RUNS/dual_prior_capture" \
    --init "$RUNS/pretrain/backbone.safetensors" --init-projector "${PS[@]}" --steps "$CAPTURE_STEPS" --decay-every 4
}

FIELD=(--batch-size 4 --image-size "$FIELD_SIZE" --pixel-samples 512 --lr 2e-4 --decay-every 1 --lr-decay 0.8
       --warmup-epochs 0.1 --num-images 4-10 --val-every 0 --ckpt-every 25 --workers 0 --threads "$THREADS" --seed 0
       --no-progress --resume ${NO_ESTIMATE[@]+"${NO_ESTIMATE[@]}"})

field() {  # the shipped model, fine-tuned on the capture scenes beside the first data, every scene at FIELD_SIZE² (the
  # 64² ones upsampled): the decoder then sees pixels finer than the 64² context, as it does on a real photograph;
  # 4-10 images per scene, the learning rate the prior run ended at (2e-4), x0.8 every epoch (125 steps); the run
  # starts from the shipped weights once and then resumes from its own checkpoints
  $RUN train "${DATA[@]}" "${FIELD_DATA[@]}" --preset demo --out "$RUNS/field" \
    --init "$REPO/geoprior/weights/demo.safetensors" --steps "$FIELD_STEPS" "${FIELD[@]}"
}

field_crops() {  # the finished field run, fine-tuned again with half of the samples cropped inside the object
  # (--interior-crops 0.5), where the outline says nothing and only the shading tells the shape
  [ -f "$RUNS/field/model.safetensors" ] || { echo "field_crops: run field to its end first" >&2; return 1; }
  $RUN train "${DATA[@]}" "${FIELD_DATA[@]}" --preset demo --out "$RUNS/field_crops" \
    --init "$RUNS/field/model.safetensors" --steps "$CROPS_STEPS" --interior-crops 0.5 "${FIELD[@]}"
}

eval_field() {  # the fine-tuned runs (field, and field_crops once it exists) against the shipped model on Table 4's
  # and the capture scenes' held-out sets ($RUNS/table_field.md)
  local d="$RUNS/data" runs=(--run "field=$RUNS/field")
  [ -d "$RUNS/field_crops" ] && runs+=(--run "field_crops=$RUNS/field_crops")
  $RUN ablation --test "$d/test_persp" --test "$d/test_ortho" --test "$d/test_fieldpersp" --test "$d/test_fieldortho" \
    --run "shipped=$REPO/geoprior/weights/demo.safetensors" "${runs[@]}" --k "$KS" --threads "$THREADS" \
    --out "$RUNS/table_field"
}

real_field() {  # the shipped model and each finished field run on the real captures (network and network + stage;
  # $RUNS/real_dev_NAME.md and .json; REAL_DEV: the diligent_crop folder), the runs with the shipped inference settings
  local real=${REAL_DEV:-$REPO/../shared/real_dev/diligent_crop} name
  local bench=(nice -n 19 $PY "$REPO/benchmarks/real_dev.py" --data "$real" --threads "$THREADS" --no-timing)
  [ -f "$RUNS/real_dev_shipped.json" ] ||
    "${bench[@]}" --json "$RUNS/real_dev_shipped.json" > "$RUNS/real_dev_shipped.md"
  for name in field field_crops; do
    [ -f "$RUNS/$name/model.safetensors" ] || continue
    [ "$RUNS/real_dev_$name.json" -nt "$RUNS/$name/model.safetensors" ] && continue  # scored since it last changed
    mkdir -p "$RUNS/$name/candidate"
    cp "$RUNS/$name/model.safetensors" "$RUNS/$name/candidate/demo.safetensors"
    cp "$REPO/geoprior/weights/demo.json" "$RUNS/$name/candidate/demo.json"
    "${bench[@]}" --checkpoint "$RUNS/$name/candidate/demo.safetensors" --json "$RUNS/real_dev_$name.json" \
      > "$RUNS/real_dev_$name.md"
  done
}

ship_field() {  # ship SHIP_RUN (field or field_crops; default field) only if, at every K, its network is better than
  # the shipped one's on the real captures (mean of the three) and on the held-out renders (mean of the four sets),
  # Table 4's two sets are no worse, and the default pipeline (network + stage) on the real captures is no worse at
  # K = 16
  nice -n 19 $PY - "$RUNS" "$REPO" "${SHIP_RUN:-field}" "$FIELD_STEPS" "$FIELD_SIZE" <<'PYEOF'
import json, sys
from pathlib import Path
from geoprior.checkpoint import read_state_dict, save_safetensors
from geoprior.models.sidecar import settings_metadata
runs, repo, name, steps, size = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5]
table = json.loads((runs / "table_field.json").read_text())["runs"]
rows = {label.split(" (")[0].split("=")[0]: r for label, r in table.items()}
old, new = rows["shipped"], rows[name]
real_old, real_new = (json.loads((runs / f"real_dev_{n}.json").read_text())["0"]["mean"] for n in ("shipped", name))
table4 = [t for t in new["by_test"] if Path(t).name in ("test_persp", "test_ortho")]
why = [f"{k} real captures, network: {real_new[k][0]:.2f} vs {real_old[k][0]:.2f}" for k in real_old
       if real_new[k][0] >= real_old[k][0]]
why += [f"{k} held-out renders: {new['mean'][k]:.2f} vs {old['mean'][k]:.2f}" for k in old["mean"]
        if new["mean"][k] >= old["mean"][k]]
why += [f"{k} {Path(t).name}: {new['by_test'][t][k]:.2f} vs {old['by_test'][t][k]:.2f}" for t in table4
        for k in old["mean"] if new["by_test"][t][k] > old["by_test"][t][k]]
if "K=16" in real_old and real_new["K=16"][1] > real_old["K=16"][1]:
    why.append(f"K=16 real captures, default: {real_new['K=16'][1]:.2f} vs {real_old['K=16'][1]:.2f}")
if why or new["note"] != "final":
    print(f"not shipping {name}: not better everywhere / not finished:", *why, sep="\n  ")
    sys.exit(0)
weights = repo / "geoprior" / "weights"
sidecar = json.loads((weights / "demo.json").read_text())
crops = " with half of the samples cropped inside the object" if name == "field_crops" else ""
sidecar["what"] += (f"; then fine-tuned here on {size}² renders lit like a dark-room capture (geoprior render "
                    f"--capture) beside the first data{crops}")
stages = "field_data field" + (" field_crops" if name == "field_crops" else "")
sidecar["recipe"] += f", then FIELD_STEPS={steps} FIELD_SIZE={size} examples/demo_recipe.sh {stages}"
sidecar["heldout_mae_deg"] = {k: sum(new["by_test"][t][k] for t in table4) / len(table4) for k in new["mean"]}
sidecar["real_dev_mae_deg"] = {k: {"network": v[0], "default": v[1]} for k, v in real_new.items()}
save_safetensors(read_state_dict(runs / name / "model.safetensors"), weights / "demo.safetensors",
                 metadata=settings_metadata(sidecar))  # the settings in the file's header too, as ship writes them
(weights / "demo.json").write_text(json.dumps(sidecar, indent=2) + "\n")
print("shipped", name, "as", weights / "demo.safetensors")
PYEOF
}

train() {  # three processes side by side: (pretrain, then prior), light, random
  local pids=() status=0
  (pretrain && prior) > "$RUNS/logs/pretrain_prior.log" 2>&1 & pids+=($!)
  light > "$RUNS/logs/light_only.log" 2>&1 & pids+=($!)
  random > "$RUNS/logs/dual_random.log" 2>&1 & pids+=($!)
  for pid in "${pids[@]}"; do wait "$pid" || status=1; done
  return $status
}

eval() {  # Table 4 in miniature -> $RUNS/table4.md (and .json)
  $RUN ablation --test "$RUNS/data/test_persp" --test "$RUNS/data/test_ortho" \
    --run "light only=$RUNS/light_only" --run "dual, random frozen prior=$RUNS/dual_random" \
    --run "dual, pretrained frozen prior=$RUNS/dual_prior" \
    --run "shipped demo model today=$REPO/geoprior/weights/demo.safetensors" --k "$KS" \
    --threads "$THREADS" --out "$RUNS/table4"
}

eval_capture() {  # the runs and least squares on the capture-like held-out scenes -> $RUNS/table_capture.md (.json)
  local d="$RUNS/data"
  $RUN ablation --test "$d/test_cap_persp" --test "$d/test_cap_ortho" --test "$d/test_dir_ortho" \
    --run "light only=$RUNS/light_only" --run "dual, random frozen prior=$RUNS/dual_random" \
    --run "dual, pretrained frozen prior=$RUNS/dual_prior" --run "the same + capture-like data=$RUNS/dual_prior_capture" \
    --k "$KS" --threads "$THREADS" --out "$RUNS/table_capture"
  $RUN ablation --test "$d/test_dir_ortho" --run "least squares (calibrated)=woodham" \
    --k "$KS" --threads "$THREADS" --out "$RUNS/table_capture_woodham"
}

ship() {  # copy dual_prior into geoprior/weights/ only if the table says it is best (else say why and stop)
  nice -n 19 $PY - "$RUNS" "$REPO" "$STEPS" "$PRE_STEPS" <<'PYEOF'
import json, sys
from pathlib import Path
from geoprior.checkpoint import read_state_dict, save_safetensors
from geoprior.models.sidecar import settings_metadata
runs, repo, steps, pre_steps = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4]
table = json.loads((runs / "table4.json").read_text())["runs"]
rows = {label.split(" (")[0].split("=")[0]: r for label, r in table.items()}
prior, light = rows["dual, pretrained frozen prior"]["mean"], rows["light only"]["mean"]
rand, shipped = rows["dual, random frozen prior"]["mean"], rows["shipped demo model today"]["mean"]
ks = list(prior)
why = [f"{k}: prior {prior[k]:.2f} vs {name} {other[k]:.2f}" for k in ks
       for name, other in (("light only", light), ("dual random", rand), ("shipped", shipped)) if prior[k] >= other[k]]
if why or "final" not in rows["dual, pretrained frozen prior"]["note"]:
    print("not shipping: the pretrained-prior model is not better everywhere / not finished:", *why, sep="\n  ")
    sys.exit(0)
weights = repo / "geoprior" / "weights"
sidecar = {
    "preset": "demo", "inference": {"max_res": 512, "tile_size": 64, "scalable": False, "pixel_samples": 1024},
    "what": "GeoUniPS 'demo' trained on this CPU on our rendered scenes; its small geometry branch was pretrained "
            "on depth + normals (geoprior train --task geometry): the backbone is frozen, as VGGT is in GeoUniPS, "
            "and the projector started from the pretrained one",
    "recipe": f"STEPS={steps} PRE_STEPS={pre_steps} examples/demo_recipe.sh render train eval ship",
    "heldout_mae_deg": prior}
# the settings travel in the file's header (a copy of it alone keeps them) and in demo.json beside it, for people
save_safetensors(read_state_dict(runs / "dual_prior" / "model.safetensors"), weights / "demo.safetensors",
                 metadata=settings_metadata(sidecar))
(weights / "demo.json").write_text(json.dumps(sidecar, indent=2) + "\n")
print("shipped", weights / "demo.safetensors")
PYEOF
}

for stage in "${stages[@]}"; do
  case "$stage" in
    render|pretrain|light|random|prior|train|eval|ship|capture|capture_prior|eval_capture|field_data|field|field_crops|\
    eval_field|real_field|ship_field)
      echo "[$(date -u +%H:%M:%S)] stage $stage"; "$stage" ;;
    *) echo "unknown stage $stage (render pretrain light random prior train eval ship capture capture_prior" \
            "eval_capture field_data field field_crops eval_field real_field ship_field)" >&2; exit 2 ;;
  esac
done
echo "[$(date -u +%H:%M:%S)] done: ${stages[*]}"
