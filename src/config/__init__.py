"""Loading a run configuration: the schema (schema.py) <- YAML files with `_base_` <- CLI overrides.

Unknown keys and wrong types are rejected by OmegaConf's structured merge before any run
directory, MLflow run or checkpoint is created; `ConfigError` carries a one-line message. The
value checks that types cannot express live in validation.py.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

from src.precision import resolve_accelerator, resolve_precision
from src.errors import ConfigError
from src.config import schema
from src.config.algorithms import algo_spec
from src.config.schema import CONFIG_DIR, RunConfig
from src.config.validation import validate

def _one_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def resolve_config_path(name: str) -> Path:
    """`--config NAME`: a file in configs/ (with or without .yaml), else a path."""
    for candidate in (CONFIG_DIR / name, CONFIG_DIR / f"{name}.yaml", Path(name)):
        if candidate.is_file():
            return candidate
    available = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
    raise ConfigError(f"config '{name}' not found in {CONFIG_DIR} or as a path; "
                      f"available: {', '.join(available[:6])}, ... ({len(available)} files)")


def _load_yaml(path: Path, seen: tuple = ()) -> DictConfig:
    if path in seen:
        raise ConfigError(f"config '{path}' includes itself through _base_")
    try:
        raw = OmegaConf.load(path)
    except Exception as exc:  # yaml errors are multi-line
        raise ConfigError(f"cannot parse config '{path}': {_one_line(exc)}") from None
    if not isinstance(raw, DictConfig):
        raise ConfigError(f"config '{path}' must be a mapping of keys, got {type(raw).__name__}")
    base = raw.pop("_base_", None)
    if base is None:
        return raw
    parent = _load_yaml((path.parent / str(base)).resolve(), seen + (path,))
    return OmegaConf.merge(parent, raw)


def load_config(name: Optional[str] = None, overrides: Optional[list] = None) -> DictConfig:
    """Schema defaults <- YAML file (with `_base_` chain) <- `key=value` overrides, then validate."""
    cfg = OmegaConf.structured(RunConfig)
    if name is not None:
        layer = _load_yaml(resolve_config_path(name).resolve())
        try:
            cfg = OmegaConf.merge(cfg, layer)
        except OmegaConfBaseException as exc:
            raise ConfigError(_merge_message(exc, None)) from None
    cfg = merge_overrides(cfg, overrides)
    validate(cfg)
    cfg.trainer.accelerator = resolve_accelerator(cfg.trainer.accelerator, algo_spec(cfg).asynchronous)
    cfg.trainer.precision = resolve_precision(cfg.trainer.precision, cfg.trainer.accelerator)
    OmegaConf.set_readonly(cfg, True)
    return cfg


def merge_overrides(cfg: DictConfig, overrides: Optional[list]) -> DictConfig:
    """`key=value` items merged in order (an error names the item's key); ${...} resolved."""
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form key=value "
                              f"(e.g. trainer.total_steps=20000)")
    items = list(overrides or [])
    try:  # one merge of them all (each merge copies the whole config) ...
        merged = OmegaConf.merge(cfg, OmegaConf.from_dotlist(items))
    except Exception:  # ... and on an error, one at a time, to name the item
        for item in items:
            try:
                layer = OmegaConf.from_dotlist([item])
            except Exception as exc:  # OmegaConf grammar and yaml parser errors
                raise ConfigError(f"bad override '{item}': {_one_line(exc)}") from None
            try:
                cfg = OmegaConf.merge(cfg, layer)
            except OmegaConfBaseException as exc:
                raise ConfigError(_merge_message(exc, item.split("=", 1)[0].strip())) from None
        merged = cfg
    cfg = merged
    try:  # interpolations (${...}) are type-checked only when resolved
        OmegaConf.resolve(cfg)
    except OmegaConfBaseException as exc:
        raise ConfigError(_merge_message(exc, None)) from None
    return cfg


def _merge_message(exc: OmegaConfBaseException, origin: Optional[str]) -> str:
    key = getattr(exc, "full_key", None) or origin
    if isinstance(exc, ConfigKeyError):
        allowed = _allowed_keys(key)
        return f"bad config key '{key}': {_one_line(exc)}" + (f"; allowed keys here: {allowed}" if allowed else "")
    expected = _field_type(key)
    return f"bad config value for '{key}': {_one_line(exc)}" + (f"; expected {expected}" if expected else "")


def _field_type(full_key: Optional[str]) -> str:
    """The schema type of a dotted key, e.g. 'int' for env.num_envs ('' if unknown)."""
    node: Any = RunConfig
    for part in (full_key or "").split("."):
        fields = {f.name: f for f in dataclasses.fields(node)} if dataclasses.is_dataclass(node) else {}
        if part not in fields:
            return ""
        node = fields[part].type
        node = vars(schema).get(node, node) if isinstance(node, str) else node  # the annotation's name
    if dataclasses.is_dataclass(node):
        return f"a mapping with keys: {', '.join(f.name for f in dataclasses.fields(node))}"
    return str(node).replace("typing.", "").replace("Optional[", "null or ").rstrip("]")


def _allowed_keys(full_key: Optional[str]) -> str:
    if not full_key:
        return ""
    parent = full_key.rsplit(".", 1)[0] if "." in full_key else ""
    node: Any = RunConfig
    for part in filter(None, parent.split(".")):
        fields = {f.name: f for f in dataclasses.fields(node)} if dataclasses.is_dataclass(node) else {}
        if part not in fields:
            return ""
        node = fields[part].default_factory() if fields[part].default_factory is not dataclasses.MISSING else None
        node = type(node) if dataclasses.is_dataclass(node) else None
        if node is None:
            return ""
    return ", ".join(f.name for f in dataclasses.fields(node)) if dataclasses.is_dataclass(node) else ""
