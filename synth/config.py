"""Configuration: a model's ``default_conf`` merged with a YAML recipe and dotted overrides.

Every configurable object in the toolkit (renderers, extractors, matchers, trainers) declares a
nested ``default_conf`` dict. User settings come from a recipe file and from ``key=value``
overrides on the command line; both are checked against the defaults, so a typo is an error that
lists the valid keys instead of a silently ignored setting.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml

#: Keys whose value is a free-form mapping (e.g. per-category lists): not checked against defaults.
OPEN = "__open__"


class ConfigError(ValueError):
    """A recipe or an override does not fit the defaults it is merged into."""


def _valid_keys(default: Mapping[str, Any], prefix: str = "") -> list[str]:
    keys = []
    for k, v in default.items():
        if k == OPEN:
            continue
        name = f"{prefix}{k}"
        if isinstance(v, Mapping) and not v.get(OPEN, False) and v:
            keys.extend(_valid_keys(v, name + "."))
        else:
            keys.append(name)
    return keys


def merge(default: Mapping[str, Any], conf: Mapping[str, Any] | None, where: str = "") -> dict:
    """Recursively merge ``conf`` into a deep copy of ``default``.

    Args:
        default: the defaults; its keys are the only valid ones (except below a mapping that
            holds ``"__open__": True``, whose content is free-form).
        conf: user values, possibly nested.
        where: dotted prefix used in error messages.

    Raises:
        ConfigError: on a key that ``default`` does not have, listing the valid keys, and on a
            value that is no mapping where ``default`` holds a section (``camera=null`` would
            otherwise drop every camera setting and fail later with a raw TypeError).
    """
    out = copy.deepcopy(dict(default))
    if conf is None:
        return out
    if not isinstance(conf, Mapping):
        raise _not_a_section(default, conf, where)
    open_section = bool(default.get(OPEN, False))
    for key, value in conf.items():
        name = f"{where}{key}"
        if key not in default and not open_section:
            valid = ", ".join(_valid_keys(default, where)) or "(none)"
            raise ConfigError(f"unknown config key '{name}'. Valid keys here: {valid}")
        base = default.get(key)
        if isinstance(base, Mapping) and base and not isinstance(value, Mapping):
            raise _not_a_section(base, value, name + ".")
        if _renamed(base, value):
            out[key] = copy.deepcopy(dict(value))
        elif isinstance(base, Mapping) and base and isinstance(value, Mapping):
            out[key] = merge(base, value, name + ".")
        else:
            out[key] = copy.deepcopy(value)
    out.pop(OPEN, None)
    return out


def _not_a_section(default: Mapping[str, Any], value: Any, where: str) -> ConfigError:
    """The error for ``value`` given where ``default`` (at dotted prefix ``where``) is a section."""
    name = where.rstrip(".")
    keys = _valid_keys(default, where) or [f"{where}KEY"]
    if not name:  # a component handed its whole settings as something other than a mapping
        return ConfigError(
            f"the settings must be a mapping of key: value, got {_shown(value)}. "
            f"Valid keys: {', '.join(keys)}"
        )
    return ConfigError(
        f"{name}={_shown(value)} is not allowed: {name} is a section of settings, not a value. "
        f"Fix: set its keys instead (e.g. {keys[0]}=VALUE on the command line, or "
        f"'{name.rsplit('.', 1)[-1]}: {{...}}' in the recipe); valid keys: {', '.join(keys)}"
    )


def _renamed(base: Any, value: Any) -> bool:
    """A section whose ``name`` changes is another component: its defaults do not carry over.

    (``matcher: {name: omniglue, ...}`` over a recipe with ``matcher: {name: lightglue, ...}``
    replaces the section; the component checks its own keys when it is built.)
    """
    return (
        isinstance(base, Mapping)
        and isinstance(value, Mapping)
        and "name" in base
        and "name" in value
        and base["name"] != value["name"]
    )


def parse_overrides(items: Iterable[str]) -> dict:
    """Turn ``["train.lr=1e-4", "render.baseline=hard"]`` into a nested dict.

    Values are parsed as YAML, so ``3`` is an int, ``[1, 2]`` a list and ``null`` is None.
    """
    nested: dict = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(
                f"override '{item}' is not of the form key=value (e.g. train.lr=1e-4)"
            )
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key or any(not p for p in key.split(".")):
            raise ConfigError(f"override '{item}' has an empty key part")
        value = yaml.safe_load(raw) if raw.strip() else ""
        node = nested
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override '{item}' conflicts with another override of '{p}'")
        node[parts[-1]] = value
    return nested


def deep_update(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict:
    """Like :func:`merge` but without key checking (used to stack recipe layers)."""
    out = copy.deepcopy(dict(base))
    for k, v in update.items():
        if _renamed(out.get(k), v):
            out[k] = copy.deepcopy(dict(v))
        elif isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_update(out[k], v)
        elif isinstance(v, Mapping) and out.get(k) is not None:
            # a recipe's `render: fast` under `render.camera.fov_deg=60` is a mistake to name,
            # not a value for the overrides to replace silently
            raise ConfigError(f"'{k}' is {out[k]!r}, not a section of settings, so {dict(v)!r} "
                              f"cannot go below it; write '{k}:' as a mapping of keys")  # fmt: skip
        else:
            out[k] = copy.deepcopy(v)
    return out


REPO_RECIPES = Path(__file__).resolve().parent.parent / "recipes"


def resolve_recipe(name_or_path: str | Path) -> Path:
    """A recipe path as given, or a name (``quick``) looked up in the repository's ``recipes/``."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    for cand in (REPO_RECIPES / f"{name_or_path}", REPO_RECIPES / f"{name_or_path}.yaml"):
        if cand.is_file():
            return cand
    known = sorted(x.stem for x in REPO_RECIPES.glob("*.yaml")) if REPO_RECIPES.is_dir() else []
    raise ConfigError(
        f"recipe '{name_or_path}' not found: it is neither a file nor one of the bundled "
        f"recipes ({', '.join(known) or 'none'}) in {REPO_RECIPES}"
    )


def load_recipe(name_or_path: str | Path, _chain: tuple[Path, ...] = ()) -> dict:
    """Read a YAML recipe; ``extends: other`` at the top level stacks it on another recipe."""
    path = resolve_recipe(name_or_path)
    if path.resolve() in _chain:
        loop = " -> ".join(str(p) for p in (*_chain, path.resolve()))
        raise ConfigError(f"recipe {path} extends itself ({loop}); remove one 'extends:'")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except UnicodeDecodeError as e:
        raise ConfigError(f"recipe {path} is not a text file ({e.reason}); give a YAML file") from e
    except yaml.YAMLError as e:
        raise ConfigError(f"recipe {path} is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"recipe {path} must hold a mapping at the top level")
    parent = data.pop("extends", None)
    if parent:
        base = load_recipe(path.parent / f"{parent}.yaml" if "/" not in parent else parent,
                           (*_chain, path.resolve()))  # fmt: skip
        data = deep_update(base, data)
    return data


def to_yaml(conf: Mapping[str, Any]) -> str:
    return yaml.safe_dump(dict(conf), sort_keys=False)


# ----------------------------------------------------------------------------- value checks
@dataclass(frozen=True)
class Check:
    """The values one config key allows, declared beside the ``default_conf`` that holds it.

    ``kind``: ``"int"`` (an integral number; ``2.5`` and ``"abc"`` are refused), ``"float"``
    (any number, or a string that reads as one: YAML reads ``1e-4`` as a string), ``"bool"``,
    ``"str"`` or ``"range"`` (a pair ``[lo, hi]`` with ``lo <= hi``, each end of kind ``of``,
    ``"float"`` or ``"int"``; it comes back as a list). ``low``/``high``: inclusive bounds;
    ``above``/``below``: exclusive bounds (of each end, for a range); ``choices``: the allowed
    values; ``optional``: ``None`` is allowed too; ``scalar``: a range may also be one number,
    which the code reading the key takes for both ends (it is kept as that number).
    """

    kind: str
    low: float | None = None
    high: float | None = None
    above: float | None = None
    below: float | None = None
    choices: tuple | None = None
    optional: bool = False
    of: str = "float"
    scalar: bool = False

    def __post_init__(self) -> None:
        # A mistyped declaration fails when its module is imported, not on a user's value.
        if self.kind not in ("int", "float", "bool", "str", "range"):
            raise ValueError(f"Check kind '{self.kind}' is unknown")
        if self.kind == "range" and (self.of not in ("int", "float") or self.choices):
            raise ValueError("a range Check needs of='int' or of='float' and no choices")

    def _bounds(self) -> str:
        """The bounds as text, e.g. ``">= 0 and <= 1"`` (empty without bounds)."""
        bounds = [
            f">= {self.low:g}" if self.low is not None else "",
            f"> {self.above:g}" if self.above is not None else "",
            f"<= {self.high:g}" if self.high is not None else "",
            f"< {self.below:g}" if self.below is not None else "",
        ]
        return " and ".join(b for b in bounds if b)

    def describe(self) -> str:
        bounds = self._bounds()
        if self.kind == "range":
            text = f"a range [lo, hi] of two {'integers' if self.of == 'int' else 'numbers'}"
            text += (f", each {bounds}" if bounds else "") + ", with lo <= hi"
            if self.scalar:
                text += ", or one number for both ends"
        elif self.choices is not None:
            text = "one of " + ", ".join(str(c) for c in self.choices)
        else:
            text = {"int": "an integer", "float": "a number", "bool": "true or false",
                    "str": "a string"}[self.kind]  # fmt: skip
            text += f" {bounds}" if bounds else ""
        return text + (" (or null)" if self.optional else "")

    def coerce(self, value: Any) -> Any:
        """``value`` in its canonical type (``2.0`` -> ``2`` for an int); ValueError if it is
        not allowed."""
        if value is None:
            if self.optional:
                return None
            raise ValueError
        if self.kind == "range":
            return self._coerce_range(value)
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            value = int(value)
        elif self.kind == "float":
            if isinstance(value, bool):
                raise ValueError
            value = float(value)  # a string that is no number raises ValueError here
            if not math.isfinite(value):  # NaN passes no bound; inf is no setting
                raise ValueError
        elif self.kind == "bool" and not isinstance(value, bool):
            raise ValueError
        elif self.kind == "str" and not isinstance(value, str):
            raise ValueError
        if self.choices is not None and value not in self.choices:
            raise ValueError
        if (
            (self.low is not None and value < self.low)
            or (self.high is not None and value > self.high)
            or (self.above is not None and not value > self.above)
            or (self.below is not None and not value < self.below)
        ):
            raise ValueError
        return value

    def _coerce_range(self, value: Any) -> Any:
        end = replace(self, kind=self.of, optional=False)  # the bounds hold for each end

        def kept(v: Any, checked: Any) -> Any:
            # a float range keeps a number as written ([0, 60] is not made [0.0, 60.0]): render
            # settings enter cache keys and protocols, which must not change for valid configs
            number = isinstance(v, (int, float)) and not isinstance(v, bool)
            return v if number and self.of == "float" else checked

        if self.scalar and isinstance(value, (int, float, str)) and not isinstance(value, bool):
            return kept(value, end.coerce(value))
        # A string is no pair: the samplers would unpack it character by character.
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise ValueError
        lo, hi = end.coerce(value[0]), end.coerce(value[1])
        if lo > hi:
            raise ValueError
        return [kept(value[0], lo), kept(value[1], hi)]


def prefixed(prefix: str, checks: Mapping[str, Check]) -> dict[str, Check]:
    """``checks`` of a sub-section, keyed by their dotted path below ``prefix``."""
    return {f"{prefix}{k}": c for k, c in checks.items()}


def check_values(conf: Mapping[str, Any], checks: Mapping[str, Check], where: str = "") -> dict:
    """``conf`` with every value that ``checks`` names checked (and numbers coerced).

    Run once when a command has built its config, before any rendering or feature work.
    Keys absent from ``conf`` (a section replaced by another component's) are not checked.

    Raises:
        ConfigError: naming the key, the value and what is allowed.
    """
    out = copy.deepcopy(dict(conf))
    for key, check in checks.items():
        node: Any = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.get(p) if isinstance(node, Mapping) else None
        if not isinstance(node, dict) or parts[-1] not in node:
            continue
        value = node[parts[-1]]
        try:
            node[parts[-1]] = check.coerce(value)
        except (TypeError, ValueError):
            raise ConfigError(
                f"{where}{key}={_shown(value)} is not allowed: it must be {check.describe()}. "
                f"Fix: set {where}{key} in the recipe or as {where}{key}=VALUE on the command line"
            ) from None
    return out


def _shown(value: Any) -> str:
    if value is None or isinstance(value, bool):
        return {None: "null", True: "true", False: "false"}[value]
    if isinstance(value, (str, int, float)):
        return str(value)
    return json.dumps(value)
