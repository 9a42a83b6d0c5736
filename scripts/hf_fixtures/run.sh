#!/usr/bin/env bash
# Remakes llarva-model/tests/fixtures/hf/ with the transformers and peft that wrote them:
# transformers 5.x and peft from PyPI in a virtual environment, transformers 4.57 beside it
# (on PYTHONPATH, for the 4.x fixture), and transformers 4.51 with peft 0.15 (the last
# transformers whose llava-hf modules have the old names, for the adapter this crate writes in
# that layout). The tests need none of this: they read the folders.
#
#   scripts/hf_fixtures/run.sh            # venv in target/hf-fixtures-venv (about 6 GB: torch)
#   VENV=/tmp/hf scripts/hf_fixtures/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=${VENV:-target/hf-fixtures-venv}
OUT=llarva-model/tests/fixtures/hf
if [[ ! -x $VENV/bin/python ]]; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q torch "transformers>=5,<6" "peft>=0.22" safetensors
fi
TF4=$VENV/transformers4
if [[ ! -d $TF4/transformers ]]; then
  "$VENV/bin/pip" install -q --target "$TF4" --no-deps "transformers==4.57.6" \
    "tokenizers>=0.22,<0.23" "huggingface_hub>=0.34,<1.0" requests urllib3 idna certifi \
    charset-normalizer
fi
TF451=$VENV/transformers451
if [[ ! -d $TF451/transformers ]]; then
  "$VENV/bin/pip" install -q --target "$TF451" --no-deps "transformers==4.51.3" \
    "tokenizers>=0.21,<0.22" "huggingface_hub>=0.30,<1.0" "peft==0.15.2" requests urllib3 \
    idna certifi charset-normalizer
fi
PY=$VENV/bin/python
MAKE=scripts/hf_fixtures/make_fixtures.py
rm -rf "$OUT.new" && mkdir -p "$OUT.new"
PYTHONPATH=$TF4 "$PY" "$MAKE" "$OUT.new/llava_hf_4x" llava_hf_4x
"$PY" "$MAKE" "$OUT.new/llava_hf_5x_rope" llava_hf_5x_rope
"$PY" "$MAKE" "$OUT.new/peft_regex_targets" peft_regex_targets
"$PY" "$MAKE" "$OUT.new/llava_original_lora" llava_original_lora
# Adapters this crate writes, then peft's logits with them.
LLARVA_HF_FIXTURES=$PWD/$OUT.new cargo test -q -p llarva-model --test hf_fixtures \
  write_adapters_for_peft -- --ignored
PYTHONPATH=$TF451 "$PY" "$MAKE" "$OUT.new/written_adapter_4x" written_adapter_4x "$OUT.new/llava_hf_4x"
"$PY" "$MAKE" "$OUT.new/written_adapter_5x" written_adapter_5x "$OUT.new/llava_hf_5x_rope"
# peft's model card is boilerplate.
find "$OUT.new" -name README.md -delete
rm -rf "$OUT" && mv "$OUT.new" "$OUT"
du -sh "$OUT"/*
echo "fixtures written to $OUT; check them with: cargo test -p llarva-model --test hf_fixtures"
