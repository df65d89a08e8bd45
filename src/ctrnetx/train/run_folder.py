"""A training run's folder: its settings, checkpoint and metrics, so that re-running the same
command resumes and a different one is refused.

`RunFolder(out).claim(settings, may_change, what, defaults)` checks `config.json` against the new
settings (ignoring the fields in `may_change`, such as the step count, which a user may raise to
train longer; a field that a run made by an older version lacks counts as unchanged when the new
value is its default in `defaults`, since options are added with defaults that keep the old
behaviour) and writes them; `load()` returns the last checkpoint (restoring torch's RNG state) or
None; `save(state)` writes one atomically, with the RNG state, so an interrupted run continues
with the same random draws it would have made.
"""

from __future__ import annotations

import json
import os

import torch

from ctrnetx.data.io import write_json
from ctrnetx.errors import InputError


class RunFolder:
    def __init__(self, out: str):
        self.out = out
        os.makedirs(out, exist_ok=True)
        self.config_path = os.path.join(out, "config.json")
        self.checkpoint_path = os.path.join(out, "checkpoint.pt")
        self.metrics_path = os.path.join(out, "metrics.jsonl")

    def claim(self, settings: dict, may_change: tuple[str, ...] = (), what: str = "run", defaults: dict | None = None) -> None:
        """Refuse (InputError) a folder that holds a run with other settings; else write `settings`.
        `defaults`: each field's default, for the fields a run made by an older version lacks."""
        if os.path.exists(self.config_path):
            try:
                with open(self.config_path) as f:
                    old = json.load(f)
            except json.JSONDecodeError:
                raise InputError(f"{self.config_path} is not valid JSON; use a new --out folder") from None
            new = json.loads(json.dumps(settings))  # as it would read back
            known = json.loads(json.dumps(defaults or {}))
            old = {**{k: known[k] for k in new if k not in old and k in known}, **old}
            changed = sorted(k for k in set(old) | set(new) if k not in may_change and old.get(k, "<none>") != new.get(k, "<none>"))
            if changed:
                raise InputError(f"{self.out} holds a {what} with other settings ({', '.join(changed)}); use a new --out folder or the same options")
        write_json(self.config_path, settings)

    def has_checkpoint(self) -> bool:
        return os.path.exists(self.checkpoint_path)

    def load(self) -> dict | None:
        """The checkpoint's contents (torch's RNG state restored), or None when there is none."""
        if not self.has_checkpoint():
            return None
        state = torch.load(self.checkpoint_path, map_location="cpu", weights_only=True)
        if "torch_rng" in state:
            torch.set_rng_state(state["torch_rng"])
        return state

    def save(self, state: dict) -> None:
        """Write the checkpoint atomically, with torch's RNG state."""
        tmp = self.checkpoint_path + ".tmp"
        torch.save({**state, "torch_rng": torch.get_rng_state()}, tmp)
        os.replace(tmp, self.checkpoint_path)
