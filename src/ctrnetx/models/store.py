"""Saving and loading keypoint models: safetensors weights with the network config in the
file's metadata (so one file is a complete model), plus the shipped default models."""

from __future__ import annotations

import json
import os
from importlib import resources

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ctrnetx.errors import InputError
from ctrnetx.models.keypoint_net import KeypointNet, KeypointNetConfig

DEFAULT_MODELS = {"panda": "panda_keypoints.safetensors"}


def save_model(model: KeypointNet, path: str, extra_metadata: dict | None = None) -> None:
    """Write weights (float32) and config atomically to `path` (.safetensors)."""
    state = {k: v.detach().contiguous().float() if v.is_floating_point() else v.contiguous() for k, v in model.state_dict().items()}
    meta = {"config": model.cfg.to_json(), **{k: json.dumps(v) for k, v in (extra_metadata or {}).items()}}
    tmp = path + ".tmp"
    save_file(state, tmp, metadata=meta)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def default_model_path(robot: str = "panda") -> str:
    if robot not in DEFAULT_MODELS:
        raise InputError(f"no built-in model for robot '{robot}'; train one with `ctrnetx train keypoints` and pass --model")
    path = str(resources.files("ctrnetx.models") / "weights" / DEFAULT_MODELS[robot])
    if not os.path.exists(path):
        raise InputError(f"the built-in model file is missing ({path}); reinstall ctrnetx or pass --model")
    return path


def load_model(path: str | None = None, robot: str = "panda") -> KeypointNet:
    """Load a keypoint model (eval mode). `path=None` loads the built-in model for `robot`."""
    path = path or default_model_path(robot)
    if not os.path.exists(path):
        raise InputError(f"model file not found: {path}")
    try:
        from safetensors import safe_open

        with safe_open(path, "pt") as f:
            meta = f.metadata() or {}
        state = load_file(path)
    except (SafetensorError, OSError, ValueError) as e:
        raise InputError(f"cannot read model {path}: {e}; it must be a .safetensors file written by ctrnetx") from None
    if "config" not in meta:
        raise InputError(f"{path} has no ctrnetx config in its metadata; was it written by `ctrnetx train keypoints`?")
    cfg = KeypointNetConfig.from_dict(json.loads(meta["config"]))
    model = KeypointNet(cfg, pretrained=False)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise InputError(f"model {path} does not match the network (missing {missing[:3]}, unexpected {unexpected[:3]})")
    model.eval()
    model.geometry = detector_geometry(path, robot)  # measured detector properties (may be {})
    return model


def detector_geometry_path(model_path: str | None, robot: str = "panda") -> str:
    """The sidecar `MODEL.geometry.json` beside a model file (the built-in model's when None)."""
    path = model_path or default_model_path(robot)
    return (path[: -len(".safetensors")] if path.endswith(".safetensors") else path) + ".geometry.json"


def detector_geometry(model_path: str | None, robot: str = "panda") -> dict:
    """Measured geometric properties of a detector, e.g. `keypoint_shrink` (where it places surface
    keypoints relative to their link's centroid, see `Robot.keypoints`), from the sidecar JSON
    written by `bench/keypoint_shrink.py --write`; `{}` when the model has none."""
    path = detector_geometry_path(model_path, robot)
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"cannot read {path}: {e}; delete it or write it again with bench/keypoint_shrink.py --write") from None
    shrink = data.get("keypoint_shrink", 1.0)
    if not isinstance(shrink, (int, float)) or not 0.0 <= shrink <= 1.5:
        raise InputError(f"{path}: keypoint_shrink must be a number in [0, 1.5], got {shrink!r}")
    std = data.get("keypoint_shrink_std", 0.0)
    if not isinstance(std, (int, float)) or not 0.0 <= std <= 1.0:
        raise InputError(f"{path}: keypoint_shrink_std must be a number in [0, 1], got {std!r}")
    return data


def average_states(states: list[dict], weights: list[float] | None = None) -> dict:
    """The weighted mean of state dicts of one architecture (`weights` sum to 1; None: equal).
    Floating-point tensors (weights and BatchNorm statistics) are averaged in float64 and cast
    back; integer ones (BatchNorm step counters) are taken from the first. Raises `InputError`
    when the states hold different tensors."""
    if not states:
        raise InputError("no models to average")
    if any(set(s) != set(states[0]) for s in states):
        raise InputError("the models have different tensors; only models of one architecture can be averaged")
    weights = [1.0 / len(states)] * len(states) if weights is None else [float(w) for w in weights]
    if len(weights) != len(states) or abs(sum(weights) - 1.0) > 1e-6 or min(weights) < 0:
        raise InputError(f"averaging weights must be one per model, non-negative and sum to 1, got {weights}")
    return {k: sum(w * s[k].double() for w, s in zip(weights, states)).to(v.dtype) if v.is_floating_point() else v for k, v in states[0].items()}


def model_metadata(path: str) -> dict:
    from safetensors import safe_open

    with safe_open(path, "pt") as f:
        meta = f.metadata() or {}
    return {k: json.loads(v) for k, v in meta.items()}


__all__ = ["average_states", "default_model_path", "detector_geometry", "detector_geometry_path", "load_model", "model_metadata", "save_model"]
