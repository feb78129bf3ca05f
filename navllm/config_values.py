"""Config nodes as plain values and as dataclasses: what every component uses to read its config.

A leaf module (OmegaConf only), so that the components whose dataclasses `navllm.config`
registers can use it without importing `navllm.config` back.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Callable, TypeVar

from omegaconf import OmegaConf

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value that cannot work, as one line that names the key, the value and the fix
    (navllm.validate raises it; its entry points print it and exit 2)."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(message)


def to_plain(config: Any) -> Any:
    """OmegaConf nodes -> plain Python containers with every interpolation resolved, also where
    they sit inside plain dicts and lists (a stage key must hash values, not `${...}` text)."""
    if OmegaConf.is_config(config):
        return OmegaConf.to_container(config, resolve=True)
    if isinstance(config, dict):
        return {k: to_plain(v) for k, v in config.items()}
    if isinstance(config, (list, tuple)):
        return [to_plain(v) for v in config]
    return config


def flatten(node: Any, sep: str = ".", prefix: str = "") -> dict[str, Any]:
    """Nested mappings (config nodes too) as one level, keys joined by `sep`, in order:
    {"a": {"b": 1}} -> {"a.b": 1}. An empty mapping gives no entry; a leaf alone is the key ""."""
    if isinstance(node, Mapping):
        return {k: v for key, value in node.items() for k, v in flatten(value, sep, f"{prefix}{key}{sep}").items()}
    return {prefix[: -len(sep)] if prefix else "": node}


def to_dataclass(schema: type[T], config: Any) -> T:
    """`config` as a `schema` instance: a config node or a plain mapping (e.g. a config read back
    from a checkpoint) with every key of the schema (whose fields are MISSING: the YAML files hold
    the values; navllm.config.base_values gives them outside a composed config); an instance
    passes through. Unknown keys, wrong types and missing keys fail as at composition, and
    `__post_init__` checks the ranges."""
    if isinstance(config, schema):
        return config
    node = OmegaConf.merge(OmegaConf.structured(schema), to_plain(config))
    return OmegaConf.to_object(node)


def store_schema(group: str, name: str, schema: type | Callable[[], Any]) -> None:
    """Store `schema` (a dataclass, or what builds its node) in Hydra's ConfigStore as
    `<group>/<name>`, for a YAML file's defaults list to merge first (navllm/config.py). A schema
    already stored is kept: building the nodes again cost ~0.2 s of every compose (the
    ablation's check composes 14)."""
    from hydra.core.config_store import ConfigStore
    from hydra.core.object_type import ObjectType

    store = ConfigStore.instance()
    if store.get_type(f"{group}/{name}.yaml") != ObjectType.CONFIG:
        node = OmegaConf.structured(schema) if isinstance(schema, type) else schema()
        store.store(group=group, name=name, node=node)
