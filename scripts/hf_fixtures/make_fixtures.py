#!/usr/bin/env python3
"""Writes the tiny Hugging Face fixtures of llarva-model/tests/fixtures/hf/ and the logits that
transformers gives on them, so that the crate's tests compare against folders transformers and
peft wrote themselves, without Python.

Each fixture is a folder with:
  - what transformers (and peft) saved: config.json, model.safetensors, adapter files;
  - tokenizer.json: a 64-word WordLevel tokenizer (the crate needs one to load a folder);
  - llarva_fixture.safetensors: the inputs (`pixel_values` 3 x 30 x 30, `input_ids` with one
    image token) and `logits`, transformers' output on them (positions x vocab, the image token
    expanded to the 25 image features as transformers does);
  - llarva_fixture.json: the versions that wrote it and what it covers.

Run it with the transformers version a fixture needs on PYTHONPATH (scripts/hf_fixtures/run.sh
installs both and runs every fixture). Weights are random (seeded) and small: each fixture is
well under 1 MB.

  python make_fixtures.py OUT_DIR FIXTURE
"""
import json
import os
import sys

import torch
import transformers
from safetensors.torch import save_file
from tokenizers import Tokenizer, models, pre_tokenizers

VOCAB = 64
IMAGE_TOKEN = 4
IMAGE = 30
PATCH = 6
FEATURES = (IMAGE // PATCH) ** 2


def tokenizer(path):
    words = ["<pad>", "<s>", "</s>", "<unk>", "<image>"] + [f"w{i}" for i in range(VOCAB - 5)]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.save(path)


def llava_config(rope_theta):
    from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig

    vision = CLIPVisionConfig(
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=3,
        num_attention_heads=4,
        image_size=IMAGE,
        patch_size=PATCH,
        projection_dim=16,
        hidden_act="quick_gelu",
    )
    text = LlamaConfig(
        vocab_size=VOCAB,
        hidden_size=32,
        intermediate_size=56,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=128,
        rms_norm_eps=1e-5,
        rope_theta=rope_theta,
        tie_word_embeddings=False,
        bos_token_id=1,
        eos_token_id=2,
        pad_token_id=0,
    )
    return LlavaConfig(
        vision_config=vision,
        text_config=text,
        image_token_index=IMAGE_TOKEN,
        projector_hidden_act="gelu",
        vision_feature_layer=-2,
        vision_feature_select_strategy="default",
    )


def perturbed(model, seed):
    """Every weight redrawn at a scale where each one matters to the logits."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("norm.weight") or "layernorm" in name or "layrnorm" in name:
                if name.endswith("weight"):
                    p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=g))
                    continue
            p.copy_(0.15 * torch.randn(p.shape, generator=g))
    return model.eval()


def with_random_lora(model, seed):
    """`model` (a peft model) with every LoRA matrix redrawn, B included (peft starts B at
    zero, which would leave the logits unchanged)."""
    g = torch.Generator().manual_seed(seed + 2)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "lora_" in name:
                p.copy_(0.2 * torch.randn(p.shape, generator=g))
    return model.eval()


def inputs(seed):
    g = torch.Generator().manual_seed(seed + 1)
    pixels = torch.randn((1, 3, IMAGE, IMAGE), generator=g)
    text = [1, IMAGE_TOKEN] + torch.randint(5, VOCAB, (10,), generator=g).tolist()
    return pixels, text


def expanded(ids):
    out = []
    for i in ids:
        out.extend([i] * FEATURES if i == IMAGE_TOKEN else [i])
    return out


def logits_of(model, pixels, ids):
    with torch.no_grad():
        out = model(input_ids=torch.tensor([expanded(ids)]), pixel_values=pixels)
    return out.logits[0].float()


def write_inputs(out, pixels, ids, logits, covers, extra=None):
    save_file(
        {
            "pixel_values": pixels[0].contiguous(),
            "input_ids": torch.tensor(ids, dtype=torch.float32),
            "logits": logits.contiguous(),
        },
        os.path.join(out, "llarva_fixture.safetensors"),
    )
    meta = {
        "covers": covers,
        "transformers": transformers.__version__,
        "torch": torch.__version__,
    }
    meta.update(extra or {})
    with open(os.path.join(out, "llarva_fixture.json"), "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")


def llava_hf(out, rope_theta, seed, covers):
    from transformers import LlavaForConditionalGeneration

    torch.manual_seed(seed)
    model = perturbed(LlavaForConditionalGeneration(llava_config(rope_theta)), seed)
    model.save_pretrained(out, safe_serialization=True)
    tokenizer(os.path.join(out, "tokenizer.json"))
    pixels, ids = inputs(seed)
    write_inputs(out, pixels, ids, logits_of(model, pixels, ids), covers)
    return model


def peft_adapter(out, seed, covers):
    """LoRA adapters written by peft with a regex `target_modules` string and no projector,
    on the llava-hf base of the same seed (saved beside them in `base/`): `adapter/` on the
    decoder, `adapter_vision/` on the decoder and the CLIP tower."""
    import peft

    base_dir = os.path.join(out, "base")
    os.makedirs(base_dir, exist_ok=True)
    base = llava_hf(base_dir, 10000.0, seed, "the base of the adapter beside it")
    for name, target in [
        ("adapter", r".*language_model.*\.(q_proj|v_proj|down_proj)"),
        # LoRA on the CLIP tower too (its attention and first MLP Linear).
        ("adapter_vision", r".*(language_model.*\.(q_proj|o_proj)|vision_tower.*\.(q_proj|out_proj|fc1))"),
    ]:
        config = peft.LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=target)
        model = with_random_lora(peft.get_peft_model(base, config), seed)
        adapter_dir = os.path.join(out, name)
        model.save_pretrained(adapter_dir)
        pixels, ids = inputs(seed)
        write_inputs(
            adapter_dir,
            pixels,
            ids,
            logits_of(model, pixels, ids),
            covers + (", on the vision tower too" if name == "adapter_vision" else ""),
            {"peft": peft.__version__},
        )
        base = model.unload()


def llava_original(out, seed, covers):
    """A LoRA run of the original LLaVA code base, as LLARVA's release keeps it: `lora/` holds
    config.json (model_type llava_llama, the mm_* keys), adapter_config.json, adapter_model.bin
    and non_lora_trainables.bin (the projector, PyTorch pickles with LLaVA's key names) and
    tokenizer.json; the base decoder is `vicuna/` (named by base_model_name_or_path) and the
    vision tower `clip/` (named by mm_vision_tower), as transformers writes a CLIPVisionModel.

    The LLaVA code base is not on PyPI: the folder is written in its layout from a llava-hf
    model, and the logits are that model's with the same adapter (the same arithmetic)."""
    import peft
    from transformers import CLIPVisionModel, LlavaForConditionalGeneration

    torch.manual_seed(seed)
    config = llava_config(10000.0)
    model = perturbed(LlavaForConditionalGeneration(config), seed)
    state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}

    def part(prefix):
        return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}

    clip = CLIPVisionModel(config.vision_config)
    tower = part("model.vision_tower.")
    # transformers 5.x's CLIPVisionModel has no `vision_model` level in memory.
    module = getattr(clip, "vision_model", clip)
    module.load_state_dict(
        {k[len("vision_model."):] if k.startswith("vision_model.") else k: v for k, v in tower.items()}
    )
    clip.save_pretrained(os.path.join(out, "clip"), safe_serialization=True)

    vicuna = os.path.join(out, "vicuna")
    os.makedirs(vicuna, exist_ok=True)
    decoder = {"model." + k: v for k, v in part("model.language_model.").items()}
    decoder["lm_head.weight"] = state["lm_head.weight"]
    save_file(decoder, os.path.join(vicuna, "model.safetensors"))
    text = config.text_config.to_dict()
    with open(os.path.join(vicuna, "config.json"), "w") as f:
        json.dump(dict(text, architectures=["LlamaForCausalLM"]), f, indent=2)

    lora_dir = os.path.join(out, "lora")
    os.makedirs(lora_dir, exist_ok=True)
    targets = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
    pattern = r".*language_model.*\.(" + "|".join(targets) + ")"
    adapted = with_random_lora(
        peft.get_peft_model(model, peft.LoraConfig(r=4, lora_alpha=8, target_modules=pattern)),
        seed,
    )
    lora = {}
    for k, v in adapted.state_dict().items():
        if "lora_" in k:
            k = k.replace(".default.", ".").replace(
                "base_model.model.model.language_model.", "base_model.model.model."
            )
            lora[k] = v.detach().clone().contiguous()
    torch.save(lora, os.path.join(lora_dir, "adapter_model.bin"))
    projector = {
        "base_model.model.model.mm_projector.0." + k[len("linear_1."):]: v
        for k, v in part("model.multi_modal_projector.").items()
        if k.startswith("linear_1.")
    }
    projector.update(
        {
            "base_model.model.model.mm_projector.2." + k[len("linear_2."):]: v
            for k, v in part("model.multi_modal_projector.").items()
            if k.startswith("linear_2.")
        }
    )
    torch.save(projector, os.path.join(lora_dir, "non_lora_trainables.bin"))
    with open(os.path.join(lora_dir, "adapter_config.json"), "w") as f:
        json.dump(
            {
                "peft_type": "LORA",
                "task_type": "CAUSAL_LM",
                "r": 4,
                "lora_alpha": 8,
                "lora_dropout": 0.05,
                "target_modules": targets,
                "bias": "none",
                "base_model_name_or_path": "../vicuna",
                "fan_in_fan_out": False,
                "inference_mode": True,
                "init_lora_weights": True,
                "modules_to_save": None,
            },
            f,
            indent=2,
        )
    original = dict(
        text,
        architectures=["LlavaLlamaForCausalLM"],
        model_type="llava_llama",
        mm_vision_tower="../clip",
        mm_hidden_size=config.vision_config.hidden_size,
        mm_projector_type="mlp2x_gelu",
        mm_vision_select_layer=-2,
        mm_vision_select_feature="patch",
        image_aspect_ratio="pad",
        mm_use_im_start_end=False,
        mm_use_im_patch_token=False,
        tune_mm_mlp_adapter=False,
    )
    with open(os.path.join(lora_dir, "config.json"), "w") as f:
        json.dump(original, f, indent=2)
    tokenizer(os.path.join(lora_dir, "tokenizer.json"))
    pixels, ids = inputs(seed)
    write_inputs(
        lora_dir,
        pixels,
        ids,
        logits_of(adapted, pixels, ids),
        covers,
        {"peft": peft.__version__},
    )


def peft_logits(out, base_dir):
    """Loads the adapter this crate wrote in `out` with peft onto the llava-hf folder
    `base_dir`, and stores peft's logits on the base fixture's input beside it."""
    import peft
    from safetensors.torch import load_file
    from transformers import LlavaForConditionalGeneration

    base = LlavaForConditionalGeneration.from_pretrained(base_dir).eval()
    model = peft.PeftModel.from_pretrained(base, out).eval()
    io = load_file(os.path.join(base_dir, "llarva_fixture.safetensors"))
    pixels = io["pixel_values"].unsqueeze(0)
    ids = [int(v) for v in io["input_ids"].tolist()]
    write_inputs(
        out,
        pixels,
        ids,
        logits_of(model, pixels, ids),
        "an adapter written by llarva (Llarva::save_adapter_as), loaded by peft onto "
        + os.path.basename(base_dir),
        {"peft": peft.__version__},
    )


def main():
    out, fixture = sys.argv[1], sys.argv[2]
    os.makedirs(out, exist_ok=True)
    major = int(transformers.__version__.split(".")[0])
    if fixture == "llava_hf_4x":
        assert major == 4, transformers.__version__
        llava_hf(out, 10000.0, 1, "LlavaForConditionalGeneration as transformers 4.x saves it")
    elif fixture == "llava_hf_5x_rope":
        assert major == 5, transformers.__version__
        llava_hf(
            out,
            500000.0,
            2,
            "LlavaForConditionalGeneration as transformers 5.x saves it, rope_theta 500 000",
        )
    elif fixture == "peft_regex_targets":
        peft_adapter(
            out,
            3,
            "a peft LoRA adapter with a regex string target_modules and no projector",
        )
    elif fixture.startswith("written_adapter_"):
        peft_logits(out, sys.argv[3])
    elif fixture == "llava_original_lora":
        llava_original(
            out,
            4,
            "a LoRA run of the original LLaVA code base: llava_llama config, PEFT adapter and "
            "non_lora_trainables.bin as PyTorch pickles, base and CLIP tower in their own folders",
        )
    else:
        sys.exit(f"unknown fixture {fixture}")


if __name__ == "__main__":
    main()
