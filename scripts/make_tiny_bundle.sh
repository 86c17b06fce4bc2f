#!/usr/bin/env bash
# Assembles the tiny demo checkpoint `assets/tiny-videovla/` (and `assets/observation.png`) from
# the committed reference fixtures: the random tiny DiT that the released VideoVLA code produced
# (tests/fixtures/pipeline/dit_sat.pt, converted to our layout), the tiny T5 + sentencepiece
# tokenizer (tests/fixtures/t5), the tiny VAE (tests/fixtures/models/vae-tiny) and norm stats of
# the real RT-1/Bridge sample episodes. Weights are random: the bundle demonstrates the layout and
# the commands, not a useful policy. Needs only a built videovla.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VIDEOVLA:-target/release/videovla}
OUT=assets/tiny-videovla
FX=tests/fixtures

rm -rf "$OUT"
mkdir -p "$OUT/tokenizer"
"$BIN" convert --checkpoint "$FX/pipeline/dit_sat.pt" --config tiny --output "$OUT" \
    --text-encoder text_encoder --tokenizer tokenizer/spiece.model --vae vae \
    --norm-stats "$FX/pipeline/norm_stats.json"
cp -r "$FX/t5/t5-a" "$OUT/text_encoder"
cp "$FX/t5/spiece.model" "$OUT/tokenizer/spiece.model"
cp -r "$FX/models/vae-tiny" "$OUT/vae"
cp "$FX/pipeline/observation.png" assets/observation.png
du -sh "$OUT"
