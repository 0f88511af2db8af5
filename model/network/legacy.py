"""Checkpoints from before model/network/, when the network was one file (model/mtrvp.py) of flat names.

Their state dicts name each parameter by that file's attribute (`state_in.weight`); the package's
modules name it by its place (`state.input.weight`). An old checkpoint still loads, for scoring as
for resuming, with no caller doing anything:
- MTRVP renames an old-keyed state dict's keys as it loads it (`rename_legacy_keys`, a load hook);
- MTRVP lists its parameters in the old file's order (`legacy_order`), the order the optimiser's
  state in every checkpoint is indexed by, and the one clip_grad_norm_ sums the gradients' norms in.
`legacy_key` maps a key of now to the one it had: compare two runs across the change with
`--rename model.network.legacy:legacy_key`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import torch

# model/mtrvp.py's attribute -> the module or parameter it is now. A key's first part is renamed,
# the rest (a submodule's own names) is as it was.
LEGACY_NAMES = {
    "state_in": "state.input",
    "state_position": "state.position",
    "state_encoder": "state.encoder",
    "image_in": "image",
    "fusion_norm": "context.norm",
    "fusion_key_norm": "context.key_norm",
    "fusion": "context.attention",
    "intent": "query.intent",
    "pool_query": "query.pooling.query",
    "pool_tokens": "query.pooling.tokens",
    "pool": "query.pooling.attention",
    "query_mlp": "query.mlp",
    "query_in": "decoder.query_in",
    "context_in": "decoder.context_in",
    "query_norm": "decoder.query_norm",
    "context_norm": "decoder.context_norm",
    "cross_attention": "decoder.cross_attention",
    "mlp_norm": "decoder.mlp_norm",
    "mlp": "decoder.mlp",
    "head_norm": "decoder.head_norm",
    "trajectory_head": "decoder.trajectory_head",
    "logit_head": "decoder.logit_head",
    "mode_queries": "decoder.mode_queries",
    "history_time": "past_frames.time",
    "history_missing": "past_frames.missing",
}


def legacy_key(key: str) -> str:
    """A state-dict key of now -> the key model/mtrvp.py gave the same tensor."""
    for old, new in LEGACY_NAMES.items():
        if key == new or key.startswith(new + "."):
            return old + key[len(new):]
    raise KeyError(f"{key!r} has no key in model/mtrvp.py")


def rename_legacy_keys(module: torch.nn.Module, state_dict: dict, prefix: str, *_) -> None:
    """A load_state_dict pre-hook: renames, in place, the keys under `prefix` that model/mtrvp.py
    named (no name of now begins as one of those did)."""
    for key in [key for key in state_dict if key.startswith(prefix)]:
        first, dot, rest = key[len(prefix):].partition(".")
        if first in LEGACY_NAMES:
            state_dict[prefix + LEGACY_NAMES[first] + dot + rest] = state_dict.pop(key)


def legacy_order(named: Iterable[tuple[str, torch.nn.Parameter]],
                 prefix: str = "") -> Iterator[tuple[str, torch.nn.Parameter]]:
    """(name, parameter) of nn.Module.named_parameters (names under `prefix`) in model/mtrvp.py's
    order: first the four vectors that file held on the model itself (the state positions, the mode
    queries, the history time and missing tokens: the names a table entry gives a parameter whole),
    as nn.Module lists a module's own parameters before its submodules', then the layers, in the
    order the modules here keep (and any part added since, where it comes)."""
    held = set(LEGACY_NAMES.values())
    return iter(sorted(named, key=lambda item: item[0][len(prefix):].lstrip(".") not in held))
