#!/usr/bin/env bash
# The chain that builds the bundled model (src/dcmotion/assets/model), every stage at its `cpu`
# preset on a prepared HumanML3D-format folder, then bundles it in float16 and evaluates it.
#
#   tools/train_bundled.sh DATA RUNS [BUNDLE_DIR]
#
# DATA: the prepared folder (e.g. ~/.cache/dcmotion/datasets/bandai-namco, from `dcmotion
# prepare bandai-namco`); RUNS: where the runs go (one sub-folder per stage); BUNDLE_DIR: where
# the bundle is written (default RUNS/bundle; copy it over src/dcmotion/assets/model to ship it).
# Each stage resumes where a killed run stopped (`--resume`), so the script can be re-run.
# The recipe (docs/results.md, "The bundled model"): the tokenizer trains 4,000 steps; the
# structural generator is the left-to-right (autoregressive) one of Table VI, 4,000 steps with
# action-balanced sampling (data.repeat_threshold=0.1); the diffusion predicts x0 and learns its
# residual on the frozen generator's own structure, each token re-drawn from one guided
# teacher-forced pass (generated_structure=1.0), so the generator trains first; it trains the
# preset's 1,500 steps, then continues to 3,000 (the cosine schedule stretched to the new end);
# a student distilled from its 4-step sampler (2 steps, 1,500 training steps) samples the
# residual in one step; last, the tokenizer's decoder alone is refit with the bone-length term
# (refit_decoder, 3,000 steps; the encoder and codebook the other stages read are kept), and the
# bundle draws the tokens with guidance 3.
# Extra overrides per stage, applied after the recipe's: TOKENIZER_ARGS, GENERATOR_ARGS,
# LENGTH_ARGS, DIFFUSION_ARGS, DISTILL_ARGS, REFIT_ARGS (key=value lists). Measured times are in docs/performance.md.
set -euo pipefail
if [ $# -lt 2 ]; then
    echo "usage: $0 DATA RUNS [BUNDLE_DIR]" >&2
    exit 2
fi
DATA=$1
RUNS=$2
BUNDLE=${3:-$RUNS/bundle}
DCMOTION=${DCMOTION:-dcmotion}
if [ ! -f "$DATA/Mean.npy" ]; then
    echo "$0: $DATA is not a prepared HumanML3D-format folder (no Mean.npy); run" \
         "'dcmotion prepare bandai-namco' first" >&2
    exit 2
fi
mkdir -p "$RUNS"

stage() {  # stage NAME OUT ARGS...: train, resuming a run that has a checkpoint
    local name=$1 out=$2
    shift 2
    local resume=()
    [ -d "$out/last" ] && resume=(--resume)
    echo "== $name -> $out $(date -u +%FT%TZ)"
    "$DCMOTION" train "$name" --config cpu --data "$DATA" --out "$out" "${resume[@]}" "$@" \
        train.progress=false
}

# shellcheck disable=SC2086  # the *_ARGS are word lists on purpose
stage tokenizer "$RUNS/tok" train.max_steps=4000 train.val_every=500 ${TOKENIZER_ARGS:-}
stage ar "$RUNS/gen" --tokenizer "$RUNS/tok" data.repeat_threshold=0.1 train.max_steps=4000 \
    ${GENERATOR_ARGS:-}
stage length "$RUNS/len" --tokenizer "$RUNS/tok" ${LENGTH_ARGS:-}
steps_done() {  # the step of a run's last checkpoint (0 without one)
    local meta=$1/last/model.json
    [ -f "$meta" ] || { echo 0; return; }
    grep -o '"step": [0-9]*' "$meta" | head -n 1 | grep -o '[0-9]*$'
}
for steps in 1500 3000; do
    if [ "$(steps_done "$RUNS/diff")" -lt $steps ]; then
        stage diffusion "$RUNS/diff" --tokenizer "$RUNS/tok" --length "$RUNS/len" \
            --generator "$RUNS/gen" model.noise.prediction=sample generated_structure=1.0 \
            train.max_steps=$steps ${DIFFUSION_ARGS:-}
    fi
done
if [ "$(steps_done "$RUNS/dist")" -lt 1500 ]; then
    stage diffusion "$RUNS/dist" --tokenizer "$RUNS/tok" --length "$RUNS/len" \
        --generator "$RUNS/gen" distill_from="$RUNS/diff" distill_steps=2 \
        distill_teacher_steps=4 distill_guidance=1 distill_precision=bfloat16 \
        generated_structure=1.0 train.max_steps=1500 train.warmup_steps=100 \
        train.val_every=500 ${DISTILL_ARGS:-}
fi
# shellcheck disable=SC2086
stage tokenizer "$RUNS/refit" refit_decoder="$RUNS/tok" model.bone_weight=1 \
    train.max_steps=3000 train.warmup_steps=100 train.val_every=500 ${REFIT_ARGS:-}
bundle() {  # the bundle's stages and settings, plus ARGS (the measured metrics)
    "$DCMOTION" bundle --model "$RUNS/dist" --tokenizer "$RUNS/refit" --generator "$RUNS/gen" \
        --length "$RUNS/len" --out "$BUNDLE" --half --sampling-steps 1 --guidance 3 \
        --smoothing 1 --force "$@"
}
echo "== bundle -> $BUNDLE $(date -u +%FT%TZ)"
bundle
echo "== evaluate $(date -u +%FT%TZ)"
"$DCMOTION" evaluate --model "$BUNDLE" --data "$DATA" --split test --replications 20 \
    --lengths both --mm-prompts 32 --mm-repeats 10 --workers 2 --json "$RUNS/eval_test.json" \
    --table "$RUNS/eval_test.md" --force
"$DCMOTION" evaluate --model "$BUNDLE" --data "$DATA" --split test_unseen --replications 20 \
    --lengths gt --diversity-pairs 60 --mm-prompts 0 --workers 2 --json "$RUNS/eval_unseen.json" \
    --table "$RUNS/eval_unseen.md" --force
echo "== model card with the measured metrics $(date -u +%FT%TZ)"
bundle --metrics "$RUNS/eval_test.json" --metrics "$RUNS/eval_unseen.json"
echo "== done $(date -u +%FT%TZ)"
