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
import json
import os
import re
import warnings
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
    dropped_heads: dict[str, int] = field(default_factory=dict)  # disabled head -> keys dropped after matching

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
        for head, n in self.dropped_heads.items():
            out.append(f"dropped the {n} keys of the {head} (disabled in this model), after checking them "
                       "against the full architecture")
        return out


CHECKPOINT_SUFFIXES = (".pt", ".pth", ".bin", ".safetensors", ".ckpt")


def _is_hub_id(s: str) -> bool:
    """``owner/name`` that is not a file-system path: no checkpoint suffix, no existing first component."""
    if not re.fullmatch(r"[A-Za-z0-9][\w.-]*/[\w.-]+", s) or os.path.exists(s):
        return False
    if s.lower().endswith(CHECKPOINT_SUFFIXES) or os.path.isdir(s.split("/")[0]):
        return False  # a path with a typo, not a repo id
    return True


def resolve_source(source: str | os.PathLike) -> Path | str:
    """Check where a checkpoint comes from without reading it: an existing path, or a hub repo id.

    A shipped checkpoint's name (``"micro"``, ``"micro-lite"``) gives its file inside the package.
    Raises CheckpointError for a path that does not exist (with the closest existing folder named),
    so that a typo is never sent to the Hugging Face Hub and is caught before a model is built.
    """
    from .weights import is_shipped, shipped_path

    if is_shipped(source):  # "micro", "micro-lite": inside the package
        try:
            return shipped_path(str(source))
        except ValueError as e:
            raise CheckpointError(str(e)) from e
    path = Path(source)
    if path.exists():
        if path.is_dir() and not any((path / n).exists() for n in HUB_FILENAMES):
            raise CheckpointError(f"checkpoint folder {str(path)!r} holds none of {HUB_FILENAMES}")
        return path
    if isinstance(source, str) and _is_hub_id(source):
        return source
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    raise CheckpointError(f"checkpoint file not found: {str(source)!r} (nearest existing folder: {str(parent)!r}); "
                          "a Hugging Face repo id looks like 'facebook/VGGT-1B'")


def download_from_hub(repo_id: str) -> Path:
    """Fetch the weights of a Hugging Face repo (``facebook/VGGT-1B``) into the local HF cache."""
    try:
        from huggingface_hub import hf_hub_download
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            f"loading {repo_id!r} from the Hugging Face Hub needs huggingface_hub (a core dependency of litevggt: pip install huggingface_hub); "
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


#: The file a hub-style folder describes its architecture in (``save_pretrained`` writes it, as upstream's
#: ``PyTorchModelHubMixin`` does: upstream's constructor arguments, plus litevggt's full architecture).
CONFIG_JSON = "config.json"
#: upstream ``VGGT.__init__`` arguments -> VGGTConfig fields (what upstream's config.json holds)
UPSTREAM_ARGS = ("img_size", "patch_size", "embed_dim", "enable_camera", "enable_point", "enable_depth", "enable_track")


def config_from_json(path: Path) -> Any:
    """The VGGTConfig a ``config.json`` (ours: ``litevggt_config``; upstream's: its constructor arguments) or a
    shipped-style ``NAME.json`` (``{"config": {...}}``) describes; None for a JSON file that names none of these
    (another tool's file: the architecture is then the caller's default)."""
    from .config import VGGTConfig

    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise CheckpointError(f"cannot read the architecture file {str(path)!r}: {e}") from None
    if not isinstance(doc, dict):
        raise CheckpointError(f"{str(path)!r} is not an architecture file (a JSON object)")
    try:
        if isinstance(doc.get("litevggt_config"), dict):
            return VGGTConfig.from_dict(doc["litevggt_config"])
        if isinstance(doc.get("config"), dict):
            return VGGTConfig.from_dict(doc["config"])
        args = {k: doc[k] for k in UPSTREAM_ARGS if k in doc}
        if not args:
            logger.info("%s names no architecture (neither litevggt's nor upstream's arguments): not used", path)
            return None
        if args.get("embed_dim", 1024) != 1024:
            raise ValueError(f"embed_dim {args['embed_dim']} (upstream's VGGT builds embed_dim 1024 only)")
        return VGGTConfig(**args)
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{str(path)!r} does not describe a VGGT architecture: {e}") from None


def config_beside(source: Any) -> Path | None:
    """The architecture file that comes with a checkpoint, or None: ``config.json`` in a hub-style folder, in a hub
    repo (fetched; None when the repo has none) or beside a ``model.*`` file; ``NAME.json`` beside ``NAME.*``."""
    if isinstance(source, Mapping) or not isinstance(source, (str, os.PathLike)):
        return None
    where = resolve_source(source)
    if isinstance(where, str):  # a hub repo id
        try:
            from huggingface_hub import hf_hub_download

            return Path(hf_hub_download(where, CONFIG_JSON))
        except Exception:  # no config.json in the repo (facebook/VGGT-1B has one; other repos may not)
            return None
    if where.is_dir():
        return where / CONFIG_JSON if (where / CONFIG_JSON).is_file() else None
    own = where.with_suffix(".json")
    if own.is_file():
        return own
    if where.stem == "model" and (where.parent / CONFIG_JSON).is_file():
        return where.parent / CONFIG_JSON
    return None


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
    where = resolve_source(source)
    path = download_from_hub(where) if isinstance(where, str) else where
    if path.is_dir():  # a hub-style snapshot folder
        path = next(path / n for n in HUB_FILENAMES if (path / n).exists())
    if path.suffix.lower() == ".safetensors":  # M.SAFETENSORS too: never handed to torch.load
        from safetensors.torch import load_file
        try:
            return dict(load_file(str(path), device=str(map_location)))
        except Exception as e:
            raise CheckpointError(f"cannot read safetensors checkpoint {str(path)!r} (truncated or corrupt?): "
                                  f"{type(e).__name__}: {e}") from e
    try:
        with warnings.catch_warnings():  # torch's note on unusual pickle protocols: the error below says more
            warnings.simplefilter("ignore", UserWarning)
            obj = torch.load(str(path), map_location=map_location, weights_only=True)
    except Exception as e:
        raise CheckpointError(f"cannot read checkpoint {str(path)!r} with torch.load(weights_only=True): "
                              f"{_torch_load_reason(e)}") from e
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"checkpoint {str(path)!r} holds a {type(obj).__name__}, not a state dict")
    return dict(obj)


def _torch_load_reason(e: BaseException) -> str:
    """The informative line of a torch.load failure, without torch's advice to disable weights_only.

    For a pickle that references code, torch names the blocked global ("Unsupported global: GLOBAL
    os.system ..."): that line is kept. Its suggestions to pass ``weights_only=False`` (which would run
    the pickle's code) are dropped.
    """
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    keep = [ln for ln in lines if "GLOBAL" in ln or "Unsupported" in ln][:1]
    if not keep:
        keep = [ln for ln in lines if "weights_only" not in ln and "WeightsUnpickler" not in ln][:1]
    text = " ".join(keep).split(" Please use")[0][:300] if keep else ""
    hint = ("the file references Python code, which litevggt never runs; re-save the weights as a plain "
            "state dict or .safetensors" if "GLOBAL" in text else
            "truncated, corrupt, or not a PyTorch file?")
    return f"{type(e).__name__}: {text} ({hint})" if text else f"{type(e).__name__} ({hint})"


def check_finite(sd: Mapping[str, Tensor]) -> None:
    """Raise CheckpointError naming the first floating-point entry (in checkpoint order) with NaN or inf."""
    for k, v in sd.items():
        if isinstance(v, Tensor) and v.is_floating_point() and v.device.type != "meta" and not bool(torch.isfinite(v).all()):
            n = int((~torch.isfinite(v)).sum())
            raise CheckpointError(f"checkpoint entry {k!r} has {n} non-finite values (NaN or inf) of {v.numel()}; "
                                  "the file is corrupt or came from a diverged training run")


def tensor_summary(sd: Mapping[str, Tensor]) -> dict[str, Any]:
    """dtypes (entries and parameters per dtype) and the non-finite entries of a filtered state dict."""
    dtypes: dict[str, dict[str, int]] = {}
    bad: list[dict[str, Any]] = []
    for k, v in sd.items():
        d = dtypes.setdefault(str(v.dtype).replace("torch.", ""), {"entries": 0, "parameters": 0})
        d["entries"] += 1
        d["parameters"] += v.numel()
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            bad.append({"key": k, "non_finite": int((~torch.isfinite(v)).sum()), "numel": v.numel()})
    return {"dtypes": dtypes, "non_finite": bad}


# Which config flag turns each head on; a disabled head has no keys in the model.
HEAD_FLAGS = {"camera_head": "enable_camera", "depth_head": "enable_depth", "point_head": "enable_point",
              "track_head": "enable_track"}


def drop_disabled_heads(model: nn.Module, sd: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, int]]:
    """Remove the keys of heads that `model` has disabled, after checking them strictly.

    A complete checkpoint (e.g. ``facebook/VGGT-1B``, with its 394 ``track_head`` keys) must load
    into a model built without the track head. The dropped head's keys are compared, name for name
    and shape for shape, with that head of the full architecture (so a checkpoint of another
    architecture is still refused); strictness for everything the model keeps is unchanged.

    Returns:
        (the state dict without those keys, {head name: number of keys dropped}).
    """
    from .config import VGGTConfig

    cfg = getattr(model, "config", None)
    if not isinstance(cfg, VGGTConfig):
        return dict(sd), {}
    present = {h: [k for k in sd if k.startswith(h + ".")] for h, flag in HEAD_FLAGS.items() if not getattr(cfg, flag)}
    present = {h: ks for h, ks in present.items() if ks}
    if not present:
        return dict(sd), {}
    from .heads import build_heads

    with torch.device("meta"):
        heads = {h: build_heads(cfg, only=h)[h] for h in present}
    for h, keys in present.items():
        ref = {f"{h}.{k}": v for k, v in heads[h].state_dict().items()}
        missing = sorted(set(ref) - set(keys))
        unexpected = sorted(set(keys) - set(ref))
        mismatched = [f"{k}: checkpoint {tuple(sd[k].shape)} vs architecture {tuple(ref[k].shape)}"
                      for k in keys if k in ref and sd[k].shape != ref[k].shape]
        if missing or unexpected or mismatched:
            parts = [f"missing ({len(missing)}): {_sample(missing, 4)}" if missing else "",
                     f"unexpected ({len(unexpected)}): {_sample(unexpected, 4)}" if unexpected else "",
                     f"shapes: {_sample(mismatched, 4)}" if mismatched else ""]
            raise CheckpointError(f"checkpoint's {h} (disabled in this model, so its keys would be dropped) does not "
                                  f"match the architecture: {'; '.join(p for p in parts if p)}. Pass the matching "
                                  "VGGTConfig (--config on the command line).")
    dropped = {h: len(ks) for h, ks in present.items()}
    out = {k: v for k, v in sd.items() if k.split(".", 1)[0] not in present}
    return out, dropped  # logged once, by load_into, from the report's notes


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
                              f"{_sample(mismatched, 6)}. Pass the matching VGGTConfig (--config on the command line).")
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
                              ". From Python, pass strict=False to load anyway (the keys are then logged).")
    return missing, unexpected


def check_checkpoint(model: nn.Module, raw: Mapping[str, Any], strict: bool = True
                     ) -> tuple[dict[str, Tensor], FilterReport, list[str], list[str]]:
    """Every check `load_into` makes, without loading: ``(state dict, report, missing, unexpected)``.

    ``model`` may live on the meta device, so that a checkpoint is checked against an architecture
    before a (possibly 1B-parameter) model is built.
    """
    sd, report = filter_checkpoint(raw)
    sd, report.dropped_heads = drop_disabled_heads(model, sd)
    missing, unexpected = check_compatible(model, sd, strict=strict)
    check_finite(sd)
    return sd, report, missing, unexpected


def load_into(model: nn.Module, source: str | os.PathLike | Mapping[str, Any], strict: bool = True,
              map_location: str | torch.device = "cpu") -> FilterReport:
    """Read, filter, check, then load. The model is untouched if any check fails.

    Checks, in order: the layout (`filter_checkpoint`); the keys of heads the model disabled
    (`drop_disabled_heads`: checked against the full architecture, then dropped); keys, shapes and
    dtypes (`check_compatible`); finiteness of every weight (`check_finite`).
    """
    sd, report, missing, unexpected = check_checkpoint(model, read_checkpoint(source, map_location=map_location),
                                                       strict=strict)
    for note in report.notes():
        logger.info("checkpoint: %s", note)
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
    suffix = path.suffix.lower()  # M.SAFETENSORS is a safetensors file, as read_checkpoint reads it
    if suffix == ".safetensors":
        from safetensors.torch import save_file
        save_file(sd, str(tmp))
    elif suffix in (".pt", ".pth", ".bin"):
        torch.save(sd, str(tmp))
    else:
        raise ValueError(f"checkpoint path must end in .safetensors, .pt, .pth or .bin; got {str(path)!r}")
    os.replace(tmp, path)
    return path
