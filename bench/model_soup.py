"""Average the weights of keypoint models that share an architecture and a training lineage (a
"model soup"): one file, the same speed as each, often better than each on data none was tuned on.

    python bench/model_soup.py OUT.safetensors MODEL.safetensors MODEL.safetensors [...]

Floating-point tensors (weights and BatchNorm statistics) are averaged; integer ones are taken
from the first model. Score the result like any model (`bench/real.py --model OUT`).
"""

from __future__ import annotations

import argparse

import torch
from safetensors.torch import load_file

from ctrnetx.errors import InputError
from ctrnetx.models.store import average_states, load_model, model_metadata, save_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("models", nargs="+")
    args = ap.parse_args()
    if len(args.models) < 2:
        ap.error("give at least two models")
    model = load_model(args.models[0])
    states = [load_file(p) for p in args.models]
    try:
        soup = average_states(states)
    except InputError as e:
        raise SystemExit(f"error: {e}") from None
    model.load_state_dict(soup)
    # provenance: the files averaged and the training step each was saved at
    save_model(model, args.out, {"soup_of": list(args.models), "step": [model_metadata(p).get("step") for p in args.models]})
    print(f"wrote {args.out}: the mean of {len(states)} models")


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    main()
