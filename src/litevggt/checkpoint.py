"""Reading, recognising and strictly loading VGGT checkpoints.

One filter (`filter_checkpoint`) recognises every layout we know and converts it to ours:
- upstream facebookresearch/vggt state dicts (our own layout, key for key);
- wrappers: ``{"model": sd}``, ``{"state_dict": sd}``, ``{"module": sd}``; DDP ``module.`` prefixes;
- the official LiteVGGT checkpoint's Transformer-Engine names (``normMlp.*``, ``._extra_state``).
Loading is strict by default and checks every key and shape *before* touching the model, so a
wrong checkpoint never leaves a half-loaded model behind.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import Tensor, nn

logger = logging.getLogger(__name__)

HUB_FILENAMES = ("model.safetensors", "model.pt")
_WRAPPER_KEYS = ("model", "state_dict", "module", "model_state_dict")
_TE_MLP = {
    "layer_norm_weight": "norm2.weight", "layer_norm_bias": "norm2.bias",
    "fc1_weight": "mlp.fc1.weight", "fc1_bias": "mlp.fc1.bias",
    "fc2_weight": "mlp.fc2.weight", "fc2_bias": "mlp.fc2.bias",
}
_TE_MLP_RE = re.compile(r"^(?P<prefix>.*)\.normMlp\.(?P<name>[a-z0-9_]+)$")


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the model; the message names the keys."""


@dataclass
class FilterReport:
    """What `filter_checkpoint` recognised and changed."""

    layout: str = "upstream"  # "upstream" | "transformer_engine"
    unwrapped: list[str] = field(default_factory=list)  # wrapper keys removed, outermost first
    stripped_prefix: str | None = None
    te_extra_state: dict[str, Any] = field(default_factory=dict)  # kept for the TE FP8 backend
    renamed: int = 0

    def notes(self) -> list[str]:
        out = []
        if self.unwrapped:
            out.append(f"unwrapped checkpoint from {' -> '.join(repr(k) for k in self.unwrapped)}")
        if self.stripped_prefix:
            out.append(f"stripped the {self.stripped_prefix!r} prefix")
        if self.layout == "transformer_engine":
            out.append(f"converted Transformer-Engine names ({self.renamed} keys renamed); "
                       f"{len(self.te_extra_state)} '_extra_state' entries (FP8 metadata) set aside: they "
                       "are used only by the Transformer-Engine FP8 backend")
        return out


def _is_hub_id(s: str) -> bool:
    return bool(re.fullmatch(r"[A-Za-z0-9][\w.-]*/[\w.-]+", s)) and not os.path.exists(s)


def download_from_hub(repo_id: str) -> Path:
    """Fetch the weights of a Hugging Face repo (``facebook/VGGT-1B``) into the local HF cache."""
    try:
        from huggingface_hub import hf_hub_download
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            f"loading {repo_id!r} from the Hugging Face Hub needs huggingface_hub: pip install 'litevggt[hub]'; "
            f"or download the weights yourself (e.g. https://huggingface.co/{repo_id}/resolve/main/model.pt) "
            "and pass the file path") from e
    errors = []
    for name in HUB_FILENAMES:
        try:
            return Path(hf_hub_download(repo_id, name))
        except Exception as e:  # network errors, missing files, offline mode
            errors.append(f"{name}: {type(e).__name__}: {e}".splitlines()[0])
    raise CheckpointError(
        f"could not get {repo_id!r} from the Hugging Face Hub ({'; '.join(errors)}). Offline? Download "
        f"https://huggingface.co/{repo_id}/resolve/main/model.pt on a machine with internet and pass its path")


def read_checkpoint(source: str | os.PathLike | Mapping[str, Any], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint into a plain dict (not yet filtered).

    Args:
        source: a state dict, a ``.safetensors`` file, a ``.pt``/``.pth``/``.bin`` file
            (``torch.load(weights_only=True)``) or a Hugging Face repo id.
    """
    if isinstance(source, Mapping):
        return dict(source)
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"checkpoint must be a path, a Hugging Face repo id or a state dict; got {type(source).__name__}")
    path = Path(source)
    if not path.exists():
        if isinstance(source, str) and _is_hub_id(source):
            path = download_from_hub(source)
        else:
            raise CheckpointError(f"checkpoint file not found: {str(source)!r}")
    if path.is_dir():
        found = [path / n for n in HUB_FILENAMES if (path / n).exists()]
        if not found:
            raise CheckpointError(f"checkpoint folder {str(path)!r} holds none of {HUB_FILENAMES}")
        path = found[0]
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        try:
            return dict(load_file(str(path), device=str(map_location)))
        except Exception as e:
            raise CheckpointError(f"cannot read safetensors checkpoint {str(path)!r} (truncated or corrupt?): "
                                  f"{type(e).__name__}: {e}") from e
    try:
        obj = torch.load(str(path), map_location=map_location, weights_only=True)
    except Exception as e:
        raise CheckpointError(f"cannot read checkpoint {str(path)!r} with torch.load(weights_only=True) "
                              f"(truncated, corrupt, or not a PyTorch file?): {type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''}") from e
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"checkpoint {str(path)!r} holds a {type(obj).__name__}, not a state dict")
    return dict(obj)


def filter_checkpoint(sd: Mapping[str, Any]) -> tuple[dict[str, Tensor], FilterReport]:
    """Convert any known layout to litevggt/upstream names. See the module docstring."""
    report = FilterReport()
    sd = dict(sd)
    while len(sd) <= 4:
        wrapper = next((k for k in _WRAPPER_KEYS if isinstance(sd.get(k), Mapping)), None)
        if wrapper is None:
            break
        report.unwrapped.append(wrapper)
        sd = dict(sd[wrapper])
    if sd and all(k.startswith("module.") for k in sd):
        report.stripped_prefix = "module."
        sd = {k[len("module."):]: v for k, v in sd.items()}
    out: dict[str, Tensor] = {}
    for k, v in sd.items():
        if k.endswith("._extra_state"):
            report.layout = "transformer_engine"
            report.te_extra_state[k] = v
            continue
        m = _TE_MLP_RE.match(k)
        if m and m.group("name") in _TE_MLP:
            report.layout = "transformer_engine"
            report.renamed += 1
            k = f"{m.group('prefix')}.{_TE_MLP[m.group('name')]}"
        if not isinstance(v, Tensor):
            raise CheckpointError(f"checkpoint entry {k!r} is a {type(v).__name__}, not a tensor")
        if k in out:
            raise CheckpointError(f"checkpoint defines {k!r} twice (after renaming)")
        out[k] = v
    return out, report


def _sample(names: list[str], n: int = 8) -> str:
    shown = ", ".join(names[:n])
    return shown + (f", ... ({len(names) - n} more)" if len(names) > n else "")


def check_compatible(model: nn.Module, sd: Mapping[str, Tensor], strict: bool = True) -> tuple[list[str], list[str]]:
    """Compare keys and shapes; raise CheckpointError for anything that cannot load.

    Returns (missing, unexpected) — both empty when strict.
    """
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    mismatched = [f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
                  for k in own if k in sd and sd[k].shape != own[k].shape]
    if own and len(missing) > 0.5 * len(own):
        raise CheckpointError(
            f"checkpoint does not fit this architecture: {len(missing)} of the model's {len(own)} keys are missing "
            f"(e.g. {_sample(missing, 4)}); unexpected keys: {_sample(unexpected, 4) or 'none'}. Is it a checkpoint "
            "of another model, or of a VGGT with another VGGTConfig?")
    if mismatched:
        raise CheckpointError(f"checkpoint shapes do not match the model for {len(mismatched)} keys: "
                              f"{_sample(mismatched, 6)}. Pass the matching VGGTConfig.")
    for k in own:
        if k in sd and not sd[k].is_floating_point() and own[k].is_floating_point():
            raise CheckpointError(f"checkpoint entry {k!r} has dtype {sd[k].dtype}; expected a floating-point tensor")
    if strict and (missing or unexpected):
        parts = []
        if missing:
            parts.append(f"missing keys ({len(missing)}): {_sample(missing)}")
        if unexpected:
            parts.append(f"unexpected keys ({len(unexpected)}): {_sample(unexpected)}")
        raise CheckpointError("checkpoint does not match the model: " + "; ".join(parts) +
                              ". Pass strict=False to load anyway (the keys are then logged).")
    return missing, unexpected


def load_into(model: nn.Module, source: str | os.PathLike | Mapping[str, Any], strict: bool = True,
              map_location: str | torch.device = "cpu") -> FilterReport:
    """Read, filter, check, then load. The model is untouched if any check fails."""
    sd, report = filter_checkpoint(read_checkpoint(source, map_location=map_location))
    for note in report.notes():
        logger.info("checkpoint: %s", note)
    missing, unexpected = check_compatible(model, sd, strict=strict)
    if missing:
        logger.warning("checkpoint: %d missing keys keep their initial values: %s", len(missing), _sample(missing))
    if unexpected:
        logger.warning("checkpoint: %d unexpected keys ignored: %s", len(unexpected), _sample(unexpected))
    own = model.state_dict()
    sd = {k: v.to(own[k].dtype) for k, v in sd.items() if k in own}
    model.load_state_dict(sd, strict=strict)
    model._checkpoint_report = report  # type: ignore[attr-defined]
    return report


def save_checkpoint(model_or_sd: nn.Module | Mapping[str, Tensor], path: str | os.PathLike) -> Path:
    """Save a state dict as ``.safetensors`` or ``.pt`` (by suffix), written atomically."""
    sd = model_or_sd.state_dict() if isinstance(model_or_sd, nn.Module) else dict(model_or_sd)
    sd = {k: v.detach().contiguous().cpu() for k, v in sd.items()}
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if path.suffix == ".safetensors":
        from safetensors.torch import save_file
        save_file(sd, str(tmp))
    elif path.suffix in (".pt", ".pth", ".bin"):
        torch.save(sd, str(tmp))
    else:
        raise ValueError(f"checkpoint path must end in .safetensors, .pt, .pth or .bin; got {str(path)!r}")
    os.replace(tmp, path)
    return path
