"""Robot-part visibility with CLIP and binary prompt pairs (CtRNet-X, few-shot).

For each part, a pair of prompts ("a photo of robot {part}", "a photo without robot {part}");
the part's visibility probability is the softmax of the two image-text similarities. Three ways
to adapt CLIP from a few shots (`method`), as compared in the paper's Table I:
- `lora` (the default, CtRNet-X): LoRA (rank 2) on the query, key and value projections of both
  encoders; only the adapters are saved.
- `coop`: CoOp prompt learning: the words "a photo" become learnable context vectors shared by
  all prompts (initialised from those words), CLIP stays frozen; only the vectors are saved.
- `full`: every CLIP weight is trained; the whole fine-tuned model is saved.
CLIP weights are never downloaded: `load_clip` reads a local checkpoint directory
(`CLIPModel.save_pretrained` layout, with its tokenizer).

Images are letterboxed to CLIP's square input (whole frame, no centre crop), so a base at the
side of a wide frame stays in view.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch

from ctrnetx.errors import InputError

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
ADAPTER_META = "ctrnetx_visibility.json"
COOP_FILE = "coop_context.safetensors"
METHODS = ("lora", "coop", "full")
COOP_PREFIX = "a photo"  # the learnable context starts as these words


@dataclass
class ClipVisibilityConfig:
    part_names: list[str]
    lora_rank: int = 2
    lora_alpha: float = 4.0
    lora_dropout: float = 0.0
    thresholds: list[float] | None = None  # per part, chosen on validation data
    clip_path: str | None = None  # the base CLIP checkpoint the adapters belong to
    method: str = "lora"  # lora | coop | full (see the module docstring)

    def prompts(self) -> list[str]:
        """2P prompts: for each part, (with, without)."""
        out = []
        for p in self.part_names:
            name = p.replace("_", " ")
            out += [f"{COOP_PREFIX} of robot {name}", f"{COOP_PREFIX} without robot {name}"]
        return out


def _require_transformers():
    try:
        import peft  # noqa: F401
        import transformers  # noqa: F401
    except ImportError:
        raise InputError("the CLIP visibility classifier needs transformers and peft: pip install 'ctrnetx[clip]'") from None


def load_clip(path: str):
    """Load a local CLIP checkpoint directory -> (model, tokenizer). Nothing is downloaded."""
    _require_transformers()
    from transformers import CLIPModel, CLIPTokenizer

    if not os.path.isdir(path):
        raise InputError(f"CLIP checkpoint folder not found: {path}")
    files = set(os.listdir(path))
    if "config.json" not in files or not any(f.endswith((".safetensors", ".bin")) for f in files):
        raise InputError(f"{path} is not a complete CLIP checkpoint: it needs config.json and model weights (save_pretrained layout)")
    if not ({"tokenizer.json", "vocab.json"} & files):
        raise InputError(f"{path} has no CLIP tokenizer files (tokenizer.json or vocab.json + merges.txt)")
    try:
        model = CLIPModel.from_pretrained(path, local_files_only=True)
        tokenizer = CLIPTokenizer.from_pretrained(path, local_files_only=True)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot load CLIP from {path}: {e}") from None
    return model, tokenizer


def letterbox(images: list[np.ndarray], size: int) -> torch.Tensor:
    """RGB uint8 images of any size -> `(B, 3, size, size)` normalised for CLIP, whole frame kept."""
    out = []
    for img in images:
        h, w = img.shape[:2]
        s = size / max(h, w)
        nh, nw = max(1, round(h * s)), max(1, round(w * s))
        canvas = np.full((size, size, 3), [int(255 * m) for m in CLIP_MEAN], np.uint8)
        y, x = (size - nh) // 2, (size - nw) // 2
        canvas[y : y + nh, x : x + nw] = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
        out.append(canvas)
    x = torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(CLIP_STD).view(1, 3, 1, 1)
    return (x - mean) / std


class ClipPartClassifier(torch.nn.Module):
    """CLIP with LoRA adapters scoring binary prompt pairs. `forward(pixels) -> (B, P)` probabilities."""

    def __init__(self, clip_model, tokenizer, cfg: ClipVisibilityConfig, adapters: str | None = None):
        super().__init__()
        _require_transformers()
        if cfg.method not in METHODS:
            raise InputError(f"unknown CLIP adaptation method '{cfg.method}': use one of {', '.join(METHODS)}")
        self.cfg = cfg
        self.tokenizer = tokenizer
        for p in clip_model.parameters():
            p.requires_grad_(cfg.method == "full" and adapters is None)
        tok = tokenizer(cfg.prompts(), padding=True, return_tensors="pt")
        self.register_buffer("input_ids", tok["input_ids"], persistent=False)
        self.register_buffer("attention_mask", tok["attention_mask"], persistent=False)
        self.context = None
        if cfg.method == "lora":
            from peft import LoraConfig, PeftModel, get_peft_model

            if adapters is not None:
                self.clip = PeftModel.from_pretrained(clip_model, adapters, is_trainable=False)
            else:
                lora = LoraConfig(r=cfg.lora_rank, lora_alpha=cfg.lora_alpha, lora_dropout=cfg.lora_dropout, target_modules=["q_proj", "k_proj", "v_proj"], bias="none")
                self.clip = get_peft_model(clip_model, lora)
        else:
            self.clip = clip_model
        if cfg.method == "coop":
            self._init_context(tokenizer, adapters)

    def _init_context(self, tokenizer, saved: str | None) -> None:
        """Learnable vectors replacing the token embeddings of `COOP_PREFIX` in every prompt."""
        n = len(tokenizer(COOP_PREFIX)["input_ids"]) - 2  # without start / end tokens
        embed = self._base().text_model.embeddings.token_embedding
        with torch.no_grad():
            init = embed(self.input_ids[:1, 1 : 1 + n])[0].clone()  # (n, D)
        if saved is not None:
            from safetensors.torch import load_file

            init = load_file(os.path.join(saved, COOP_FILE))["context"]
        self.context = torch.nn.Parameter(init, requires_grad=saved is None)

        def replace_prefix(_module, _inputs, output):
            if output.shape[0] != self.input_ids.shape[0]:
                return output
            out = output.clone()
            out[:, 1 : 1 + n] = self.context.to(output.dtype)
            return out

        embed.register_forward_hook(replace_prefix)

    def _base(self):
        """The plain `CLIPModel` (inside the LoRA wrapper for `lora`)."""
        return self.clip.base_model.model if self.cfg.method == "lora" else self.clip

    @property
    def image_size(self) -> int:
        return int(self._base().config.vision_config.image_size)

    def logits(self, pixels: torch.Tensor) -> torch.Tensor:
        """`(B, P, 2)` scaled similarities to the (with, without) prompts of each part."""
        base = self._base()
        img = base.get_image_features(pixel_values=pixels).pooler_output
        txt = base.get_text_features(input_ids=self.input_ids, attention_mask=self.attention_mask).pooler_output
        img = img / img.norm(dim=-1, keepdim=True)
        txt = txt / txt.norm(dim=-1, keepdim=True)
        sim = base.logit_scale.exp() * img @ txt.T  # (B, 2P)
        return sim.view(sim.shape[0], len(self.cfg.part_names), 2)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(pixels), -1)[..., 0]

    def visible(self, prob: np.ndarray) -> np.ndarray:
        """Decisions `(B, P)` bool from probabilities, with the validation-chosen thresholds."""
        t = np.asarray(self.cfg.thresholds if self.cfg.thresholds else [0.5] * len(self.cfg.part_names))
        return prob >= t[None, :]

    def predict(self, images: list[np.ndarray], batch_size: int = 16) -> np.ndarray:
        """Visibility probabilities `(B, P)` for RGB uint8 frames."""
        self.eval()
        out = []
        with torch.no_grad():
            for i in range(0, len(images), batch_size):
                out.append(self(letterbox(images[i : i + batch_size], self.image_size)).numpy())
        return np.concatenate(out)

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        if self.cfg.method == "coop":
            return [self.context]
        return [p for p in self.clip.parameters() if p.requires_grad]

    def save_adapters(self, folder: str) -> None:
        """Write what was trained (LoRA adapters, CoOp context, or the whole fine-tuned CLIP with
        its tokenizer) and the classifier settings (method, parts, thresholds)."""
        os.makedirs(folder, exist_ok=True)
        if self.cfg.method == "coop":
            from safetensors.torch import save_file

            save_file({"context": self.context.detach().contiguous()}, os.path.join(folder, COOP_FILE))
        else:
            self.clip.save_pretrained(folder)
            if self.cfg.method == "full":
                self.tokenizer.save_pretrained(folder)
        with open(os.path.join(folder, ADAPTER_META), "w") as f:
            json.dump(asdict(self.cfg), f, indent=1)


def load_classifier(clip_path: str | None, adapters: str | None = None, part_names: list[str] | None = None, method: str = "lora") -> ClipPartClassifier:
    """A CLIP part classifier: base checkpoint `clip_path` (default: the one recorded with the
    adapters) plus saved adapters, or a fresh classifier for `part_names` adapted by `method`."""
    if adapters is not None:
        meta = os.path.join(adapters, ADAPTER_META)
        if not os.path.exists(meta):
            raise InputError(f"{adapters} holds no ctrnetx visibility adapters ({ADAPTER_META} missing); train them with `ctrnetx train visibility`")
        with open(meta) as f:
            cfg = ClipVisibilityConfig(**json.load(f))
        if cfg.method == "full":  # the folder holds the whole fine-tuned CLIP
            clip_path = adapters
        clip_path = clip_path or cfg.clip_path
        if not clip_path:
            raise InputError("no CLIP checkpoint given for these adapters")
        model, tok = load_clip(clip_path)
    else:
        model, tok = load_clip(clip_path)
        if not part_names:
            raise InputError("new CLIP adapters need the robot's part names")
        cfg = ClipVisibilityConfig(part_names=list(part_names), method=method)
    return ClipPartClassifier(model, tok, cfg, adapters)


def choose_thresholds(prob: np.ndarray, labels: np.ndarray) -> list[float]:
    """Per part, the threshold in (0, 1) with the best accuracy on validation `prob, labels (N, P)`."""
    out = []
    cands = np.linspace(0.05, 0.95, 19)
    for p in range(prob.shape[1]):
        acc = [((prob[:, p] >= t) == labels[:, p].astype(bool)).mean() for t in cands]
        best = np.flatnonzero(np.isclose(acc, max(acc)))
        out.append(float(cands[best[len(best) // 2]]))
    return out
