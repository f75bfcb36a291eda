"""Profiles: load (a built-in name or a partial YAML file), override with --set, validate once.

A profile file holds `base: <profile>` and only the fields it changes; `configs/paper.yaml` is the
full tree and the built-in `local` and `smoke` are deltas of it. `--set a.b=value` may change only a
field that exists; values are YAML without anchors, aliases or a key given twice. The result is a frozen
`jobs.config.Profile`; every error is a `ConfigError` naming the field and the allowed values.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from configs import CONFIG_DIR, PROFILES
from jobs.config import Profile

MAX_YAML_BYTES = 1_000_000
MAX_YAML_DEPTH = 16
MAX_BASES = 8


class ConfigError(ValueError):
    """A bad profile, override or CLI value; raised before any job starts."""


def is_profile_file(name: str) -> bool:
    return name.endswith((".yaml", ".yml")) or "/" in name


def profile_label(name: str) -> str:
    """The name a profile argument goes by (the file stem for a profile file)."""
    return Path(name).stem if is_profile_file(name) else name


def load_profile(name: str, sets: list[str] | None = None) -> Profile:
    """The validated profile `name` (built-in or FILE.yaml) with `sets` applied."""
    tree = _resolve(name, depth=0)
    for item in sets or []:
        apply_set(tree, item)
    return validate(tree)


def load_tree(name: str, sets: list[str] | None = None) -> dict:
    """The profile as a plain dict (for diffs against another profile)."""
    return load_profile(name, sets).model_dump(mode="json")


def _resolve(name: str, depth: int) -> dict:
    if depth > MAX_BASES:
        raise ConfigError(f"profile {name!r}: more than {MAX_BASES} levels of base:")
    if is_profile_file(name):
        path = Path(name)
        if not path.is_file():
            raise ConfigError(f"profile file {name!r} does not exist")
        text, where = path.read_text(encoding="utf-8", errors="replace"), str(path)
    elif name in PROFILES:
        text, where = (CONFIG_DIR / f"{name}.yaml").read_text(), name
    else:
        raise ConfigError(f"unknown profile {name!r}; allowed: {', '.join(PROFILES)} or a FILE.yaml")
    tree = parse_yaml(text, where)
    if not isinstance(tree, dict):
        raise ConfigError(f"profile {where}: must be a mapping of fields")
    base = tree.pop("base", None)
    if base is None:
        if where != "paper" and "name" not in tree:
            raise ConfigError(f"profile {where}: needs `base: {'|'.join(PROFILES)}` (or every field)")
        return tree
    if not isinstance(base, str) or (base not in PROFILES and not is_profile_file(base)):
        raise ConfigError(f"profile {where}: base must be one of {', '.join(PROFILES)}, got {base!r}")
    if is_profile_file(base) and is_profile_file(name):
        base = str(Path(name).parent / base)
    merged = _resolve(base, depth + 1)
    _merge(merged, tree, "")
    merged["name"] = tree.get("name", profile_label(name))
    return merged


def _merge(into: dict, delta: dict, where: str) -> None:
    for k, v in delta.items():
        if k not in into:
            raise ConfigError(f"unknown field {where + str(k)!r}; allowed: {', '.join(sorted(map(str, into)))}")
        if isinstance(v, dict) and isinstance(into[k], dict):
            _merge(into[k], v, f"{where}{k}.")
        else:
            into[k] = v


class _UniqueKeys(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a mapping that names one key twice (it would keep the last silently)."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                raise ConfigError(f"{self.name}: line {key_node.start_mark.line + 1}: YAML merge keys (<<) are not "
                                  "allowed; write the fields out (a profile file changes its `base:` profile field "
                                  "by field)")
            key = self.construct_object(key_node, deep=deep)
            if isinstance(key, str) and key in seen:
                raise ConfigError(f"{self.name}: key {key!r} appears twice in one mapping (lines {seen[key]} and "
                                  f"{key_node.start_mark.line + 1}); give it once")
            if isinstance(key, str):
                seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep)


def parse_yaml(text: str, where: str) -> Any:
    """YAML with no anchors or aliases, no key twice in a mapping, at most MAX_YAML_DEPTH levels deep;
    errors as ConfigError."""
    if len(text) > MAX_YAML_BYTES:
        raise ConfigError(f"{where}: more than {MAX_YAML_BYTES} bytes of YAML")
    try:
        depth = 0
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                raise ConfigError(f"{where}: YAML anchors and aliases (&, *) are not allowed")
            if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                depth += 1
                if depth > MAX_YAML_DEPTH:
                    raise ConfigError(f"{where}: nested more than {MAX_YAML_DEPTH} levels deep")
            elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                depth -= 1
        loader = _UniqueKeys(text)
        loader.name = where
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except ConfigError:
        raise
    except (yaml.YAMLError, RecursionError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"{where}: not valid YAML ({first})") from None


def apply_set(cfg: dict, item: str) -> None:
    if "=" not in item:
        raise ConfigError(f"--set expects key=value, got {item!r}")
    path, raw = item.split("=", 1)
    parts = path.strip().split(".")
    node = cfg
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            where = ".".join(parts[:i]) or "<top level>"
            allowed = ", ".join(sorted(node)) if isinstance(node, dict) else "(not a section)"
            raise ConfigError(f"unknown --set field {path!r}: {part!r} is not in {where}; allowed: {allowed}")
        if i == len(parts) - 1:
            old, new = node[part], _parse_value(raw, path)
            if isinstance(old, dict) and new is not None:   # null turns an optional section off (act1.latched)
                raise ConfigError(f"--set {path!r} names a section; allowed fields: {', '.join(sorted(old))} "
                                  "(or null where the section is optional)")
            node[part] = new
        else:
            node = node[part]


def _parse_value(raw: str, path: str) -> Any:
    """YAML value, with YAML 1.1's gap filled: '1e30' and '3e-4' are numbers, not strings."""
    v = parse_yaml(raw, f"--set {path}")
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v


def validate(tree: dict) -> Profile:
    """The typed profile, or ConfigError naming the first bad field."""
    try:
        return Profile.model_validate(tree)
    except ValidationError as exc:
        raise ConfigError(_describe(exc.errors()[0])) from None


# pydantic error type -> what the field must be
_SIMPLE = {"finite_number": "a finite number", "int_type": "an integer", "int_parsing": "an integer",
           "int_from_float": "an integer", "float_type": "a number", "float_parsing": "a number",
           "string_type": "a string", "bool_type": "true or false"}


def _describe(err: dict) -> str:
    loc = ".".join(str(p) for p in err["loc"] if not isinstance(p, int) and p != "[key]")
    kind, ctx, value = err["type"], err.get("ctx", {}), err.get("input")
    what = "integer" if isinstance(value, int) or "int" in kind else "number"
    shown = _short(value)
    if kind == "literal_error":
        allowed = ", ".join(re.findall(r"'([^']*)'", str(ctx.get("expected", "")))) or str(ctx.get("expected"))
        return f"{loc}: unknown value {shown}; allowed: {allowed}"
    if kind == "extra_forbidden":
        return f"unknown field {loc!r}"
    if kind == "missing":
        return f"missing field {loc!r}"
    if kind in ("greater_than", "greater_than_equal"):
        bound = ctx.get("gt", ctx.get("ge"))
        if bound == 0:
            need = "a positive" if kind == "greater_than" else "a non-negative"
            return f"{loc} must be {need} {what}, got {shown}"
        return f"{loc} must be {'>' if kind == 'greater_than' else '>='} {bound}, got {shown}"
    if kind in ("less_than_equal", "less_than"):
        return f"{loc} must be <= {ctx.get('le', ctx.get('lt'))}, got {shown}"
    if kind in _SIMPLE:
        return f"{loc} must be {_SIMPLE[kind]}, got {shown}"
    if kind in ("too_short", "too_long"):
        low, high = ctx.get("min_length"), ctx.get("max_length")
        size = f"at least {low} value{'s' * (low != 1)}" if kind == "too_short" else f"at most {high} values"
        return f"{loc} must be a list of {size}, got {shown}"
    if kind in ("list_type", "dict_type", "model_type", "model_attributes_type"):
        return f"{loc} must be a {'list' if kind == 'list_type' else 'section'}, got {shown}"
    if kind == "string_pattern_mismatch":
        return f"{loc} must match {ctx.get('pattern')}, got {shown}"
    if kind == "value_error":
        msg = str(err["msg"]).removeprefix("Value error, ")
        return msg if not loc or msg.startswith(loc) else f"{loc}: {msg}"
    return f"{loc}: {err['msg']} (got {shown})"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def config_hash(cfg: Profile) -> str:
    return hash_of(cfg.model_dump(mode="json"))


def hash_of(dumped: dict) -> str:
    """`config_hash` of a profile already dumped to JSON-able data (a run's recorded ``config``)."""
    return hashlib.sha256(json.dumps(dumped, sort_keys=True).encode()).hexdigest()[:16]
