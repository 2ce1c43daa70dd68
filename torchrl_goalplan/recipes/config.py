"""Recipe configs: documented, validated dataclasses read from YAML plus ``--key value`` flags.

A recipe's config is a dataclass that subclasses :class:`RecipeConfig`. Every field carries its
documentation as an attribute docstring, the string literal right under it (what Sphinx's
autodoc shows too), so the command line's ``--help`` lists every field with its doc, type and
default without a second copy of the text::

    @dataclass
    class MyConfig(RecipeConfig):
        steps: int = 1000
        "Gradient steps (any string literal under a field is its doc)."

Values are resolved in this order, each overriding the previous one: the dataclass defaults,
a named preset (``presets``, e.g. ``"quick"`` or ``"paper"``), a YAML file, then the
``--key value`` overrides. Keys are field names, with ``-`` or ``_``. A value is converted to
the field's annotated type (``int``, ``float``, ``bool``, ``str``, ``tuple[int, ...]``,
``X | None``, ``Literal[...]``); an unknown key or a value that does not convert raises a
:class:`ConfigError` that names the field and what it accepts.

Examples:
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class Demo(RecipeConfig):
    ...     steps: int = 10
    ...     "Gradient steps."
    ...     cells: tuple[int, ...] = (64, 64)
    ...     "Hidden widths."
    ...     presets = {"quick": {"steps": 2}}
    >>> cfg = Demo.from_sources(preset="quick", overrides=["--cells", "8", "8", "8"])
    >>> cfg.steps, cfg.cells
    (2, (8, 8, 8))
    >>> try:
    ...     Demo.from_sources(overrides=["--stesp", "3"])
    ... except ConfigError as err:
    ...     print(err)
    command line: Demo has no field 'stesp' (did you mean ['steps']?)
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import textwrap
import types
import typing
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal, get_args, get_origin

__all__ = ["ConfigError", "RecipeConfig", "parse_overrides"]


class ConfigError(ValueError):
    """A config value, key, file or preset is invalid; the message names which and why."""


_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def _convert(value: Any, tp: Any, name: str) -> Any:
    """Convert ``value`` (a YAML value or a list of command-line strings) to type ``tp``."""
    origin, args = get_origin(tp), get_args(tp)
    if origin in (typing.Union, types.UnionType):
        scalar = value[0] if isinstance(value, list) and len(value) == 1 else value
        if scalar is None or (isinstance(scalar, str) and scalar.lower() in ("none", "null")):
            if type(None) in args:
                return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(value, arg, name)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError("; ".join(errors))
    if origin is Literal:
        scalar = value[0] if isinstance(value, list) and len(value) == 1 else value
        for choice in args:
            if scalar == choice or str(scalar) == str(choice):
                return choice
        raise ConfigError(f"{name}: {scalar!r} is not one of {list(args)}")
    if origin in (tuple, list):
        items = value if isinstance(value, (list, tuple)) else [value]
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            out = [_convert(v, args[0], name) for v in items]
        elif origin is tuple and args:
            if len(items) != len(args):
                raise ConfigError(f"{name}: needs {len(args)} values, got {len(items)}")
            out = [_convert(v, a, name) for v, a in zip(items, args, strict=True)]
        else:
            inner = args[0] if args else str
            out = [_convert(v, inner, name) for v in items]
        return tuple(out) if origin is tuple else out
    if tp is dict or origin is dict:
        return _convert_mapping(value, name)
    if isinstance(value, list):
        if len(value) != 1:
            raise ConfigError(f"{name}: takes one value, got {value}")
        value = value[0]
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in _TRUE | _FALSE:
            return value.lower() in _TRUE
        raise ConfigError(f"{name}: {value!r} is not a boolean (true/false)")
    if tp in (int, float):
        if isinstance(value, bool):
            raise ConfigError(f"{name}: {value!r} is not {tp.__name__}")
        try:
            out = tp(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: {value!r} is not {tp.__name__}") from None
        if tp is int and isinstance(value, float) and value != out:
            raise ConfigError(f"{name}: {value!r} is not an integer")
        return out
    if tp is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ConfigError(f"{name}: {value!r} is not a string")
        return str(value)
    raise ConfigError(f"{name}: unsupported field type {tp!r}")


def _convert_mapping(value: Any, name: str) -> dict[str, Any]:
    """A mapping from YAML, from ``"{k: v}"`` or from ``["k=v", ...]`` (values parsed as YAML)."""
    import yaml

    if isinstance(value, Mapping):
        return dict(value)
    words = value if isinstance(value, list) else [value]
    if len(words) == 1 and isinstance(words[0], str) and words[0].lstrip().startswith("{"):
        try:
            parsed = yaml.safe_load(words[0])
        except yaml.YAMLError as err:
            raise ConfigError(f"{name}: {words[0]!r} is not a YAML mapping ({err})") from None
        if isinstance(parsed, dict):
            return parsed
    out = {}
    for word in words:
        key, eq, raw = str(word).partition("=")
        if not eq or not key:
            raise ConfigError(f"{name}: {word!r} is not key=value (or a YAML mapping '{{k: v}}')")
        out[key] = yaml.safe_load(raw)
    return out


def _type_name(tp: Any) -> str:
    origin, args = get_origin(tp), get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in args)
    if origin is Literal:
        return "{" + ", ".join(str(a) for a in args) + "}"
    if tp is dict or origin is dict:
        return "key=value ..."
    if origin in (tuple, list):
        if len(args) == 2 and args[1] is Ellipsis:
            return f"{_type_name(args[0])} ..."
        return " ".join(_type_name(a) for a in args) or "values"
    return "none" if tp is type(None) else getattr(tp, "__name__", str(tp))


def parse_overrides(argv: Sequence[str]) -> dict[str, list[str]]:
    """Split ``["--key", "v1", "v2", "--flag", "--k=v"]`` into ``{key: [values]}``.

    A key without values (``--flag``) means ``true``; ``--no-flag`` means ``false``.

    Args:
        argv: the command-line words after the recipe name.

    Returns:
        Field name (``-`` turned into ``_``) -> the strings that followed it.

    Raises:
        ConfigError: if a value comes before any ``--key``.
    """
    out: dict[str, list[str]] = {}
    key: str | None = None
    for word in argv:
        if word.startswith("--") and len(word) > 2 and not _is_number(word):
            name, eq, value = word[2:].partition("=")
            key = name.replace("-", "_")
            out[key] = [value] if eq else []
        elif key is None:
            raise ConfigError(f"{word!r} comes before any --key")
        else:
            out[key].append(word)
    for k in list(out):
        if not out[k]:
            if k.startswith("no_"):
                del out[k]
                out[k[3:]] = ["false"]
            else:
                out[k] = ["true"]
    return out


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


#: Display names of the task families, for error messages.
_FAMILY_NAMES = {"metaworld": "Meta-World", "fetch": "Fetch", "pointmaze": "PointMaze"}


@dataclasses.dataclass
class RecipeConfig:
    """Base of the recipes' configs: loading, overrides, validation hooks and ``--help`` text.

    Subclasses are dataclasses whose fields have attribute docstrings; they may define
    ``presets`` (name -> field values), ``renamed`` (former field name -> its name now: a
    config file, a saved run or a command line with the former name still loads, with a
    :class:`DeprecationWarning`) and a :meth:`validate` that raises :class:`ConfigError`.
    """

    presets: ClassVar[dict[str, dict[str, Any]]] = {}
    renamed: ClassVar[dict[str, str]] = {}

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check the values together (ranges, combinations); subclasses extend it.

        Raises:
            ConfigError: naming the offending field.
        """

    def check_at_least(self, minimum: float, *names: str) -> None:
        """Refuse any of the fields ``names`` below ``minimum`` (for :meth:`validate`).

        Args:
            minimum: the smallest allowed value.
            *names: field names.

        Raises:
            ConfigError: naming the first field below ``minimum``.
        """
        for name in names:
            if getattr(self, name) < minimum:
                raise ConfigError(f"{name} must be >= {minimum}, got {getattr(self, name)}")

    def check_choices(
        self, name: str, choices: Sequence[str], *, allow_empty: bool = False
    ) -> None:
        """Refuse values of the field ``name`` (a string or a tuple of them) not in ``choices``.

        Args:
            name: field name (e.g. ``"methods"``).
            choices: the allowed values.
            allow_empty: accept an empty tuple.

        Raises:
            ConfigError: naming the field, the unknown values and the choices.
        """
        value = getattr(self, name)
        values = (value,) if isinstance(value, str) else tuple(value)
        bad = [v for v in values if v not in choices]
        if bad or not (values or allow_empty):
            raise ConfigError(f"{name}: unknown {bad or 'none given'}; choose from {list(choices)}")

    def check_task(self, *families: str, field: str = "task") -> Any:
        """The :class:`~torchrl_goalplan.envs.TaskSpec` of the task field, checked.

        Args:
            *families: the task families the recipe runs (``"metaworld"``, ``"fetch"``,
                ``"pointmaze"``); none given: any task of the table.
            field: the field holding the task id.

        Returns:
            The task's spec.

        Raises:
            ConfigError: for an unknown task id (listing the known ones) or another family.
        """
        from torchrl_goalplan.envs import get_task

        task = getattr(self, field)
        try:
            spec = get_task(task)
        except (KeyError, ValueError) as err:
            raise ConfigError(f"{field}: {err}") from None
        if families and spec.family not in families:
            names = " or ".join(_FAMILY_NAMES.get(f, f) for f in families)
            raise ConfigError(f"{field}: this recipe runs {names} tasks, not {task!r}")
        return spec

    # ------------------------------------------------------------------ introspection
    @classmethod
    def field_docs(cls) -> dict[str, str]:
        """Field name -> its attribute docstring, over the class and its bases."""
        docs: dict[str, str] = {}
        for klass in reversed(cls.__mro__):
            if not (dataclasses.is_dataclass(klass) and issubclass(klass, RecipeConfig)):
                continue
            try:
                source = textwrap.dedent(inspect.getsource(klass))
            except (OSError, TypeError):
                continue
            body = ast.parse(source).body[0].body
            for node, nxt in zip(body, body[1:], strict=False):
                if (
                    isinstance(node, ast.AnnAssign)
                    and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)
                ):
                    docs[node.target.id] = inspect.cleandoc(nxt.value.value)
        return docs

    @classmethod
    def field_types(cls) -> dict[str, Any]:
        """Field name -> its resolved type annotation."""
        hints = typing.get_type_hints(cls)
        return {f.name: hints[f.name] for f in dataclasses.fields(cls)}

    @classmethod
    def help_text(cls) -> str:
        """Every field with its type, default and doc (what ``--help`` prints)."""
        docs, types_ = cls.field_docs(), cls.field_types()
        defaults = cls().to_dict()
        lines = []
        for name, tp in types_.items():
            doc = docs.get(name, "")
            head = f"  --{name.replace('_', '-')} {_type_name(tp)} (default: {defaults[name]!r})"
            lines.append(head)
            for part in textwrap.wrap(doc, 88):
                lines.append(f"      {part}")
        if cls.presets:
            lines.append("")
            lines.append("presets: " + ", ".join(sorted(cls.presets)))
        return "\n".join(lines)

    # ------------------------------------------------------------------ construction
    @classmethod
    def renamed_fields(cls) -> dict[str, str]:
        """Former field name -> its name now, over the class and its bases."""
        out: dict[str, str] = {}
        for klass in reversed(cls.__mro__):
            out.update(vars(klass).get("renamed", {}))
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], *, source: str = "config") -> RecipeConfig:
        """Build from a mapping of field values (YAML-like: lists for tuples).

        Args:
            values: field name (``-`` or ``_``) -> value.
            source: where the values come from, for error messages.

        Returns:
            The validated config.

        Raises:
            ConfigError: on an unknown field, a value of the wrong type or a failed check.
        """
        return cls()._replace(values, source=source)

    def _replace(self, values: Mapping[str, Any], *, source: str) -> RecipeConfig:
        return self._build({**self._values(), **self._convert_all(values, source)}, source)

    def _values(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def _convert_all(cls, values: Mapping[str, Any], source: str) -> dict[str, Any]:
        types_ = cls.field_types()
        renamed = cls.renamed_fields()
        out = {}
        for raw_key, value in values.items():
            key = str(raw_key).replace("-", "_")
            if key in renamed and key not in types_:
                warnings.warn(
                    f"{source}: {cls.__name__}'s field {key!r} is now {renamed[key]!r}; the "
                    "former name will be refused in the next release",
                    DeprecationWarning,
                    stacklevel=3,
                )
                key = renamed[key]
            if key not in types_:
                close = difflib.get_close_matches(key, list(types_), n=3)
                hint = f" (did you mean {close}?)" if close else ""
                raise ConfigError(f"{source}: {cls.__name__} has no field {key!r}{hint}")
            out[key] = _convert(value, types_[key], f"{source}: {key}")
        return out

    @classmethod
    def _build(cls, values: dict[str, Any], source: str) -> RecipeConfig:
        try:
            return cls(**values)
        except ConfigError:
            raise
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{source}: {err}") from err

    @classmethod
    def from_sources(
        cls,
        *,
        preset: str | None = None,
        yaml_path: str | Path | None = None,
        overrides: Sequence[str] | Mapping[str, Any] = (),
    ) -> RecipeConfig:
        """Defaults, then a preset, then a YAML file, then ``--key value`` overrides.

        Args:
            preset: a key of ``presets``.
            yaml_path: a YAML mapping of field values.
            overrides: command-line words (``["--steps", "10"]``) or a mapping.

        Returns:
            The validated config.

        Raises:
            ConfigError: on an unknown preset, an unreadable YAML file or a bad value.
        """
        # each source's values are converted (errors name the source), then the merged
        # values are validated once: a preset may need a field that a later source gives
        values = cls()._values()
        sources = ["defaults"]
        if preset is not None:
            if preset not in cls.presets:
                raise ConfigError(
                    f"unknown preset {preset!r} for {cls.__name__}; known: {sorted(cls.presets)}"
                )
            sources.append(f"preset {preset!r}")
            values.update(cls._convert_all(cls.presets[preset], sources[-1]))
        if yaml_path is not None:
            sources.append(str(yaml_path))
            values.update(cls._convert_all(_read_yaml(yaml_path), sources[-1]))
        if overrides:
            raw = parse_overrides(overrides) if not isinstance(overrides, Mapping) else overrides
            sources.append("command line")
            values.update(cls._convert_all(raw, sources[-1]))
        return cls._build(values, " + ".join(sources))

    # ------------------------------------------------------------------ output
    def to_dict(self) -> dict[str, Any]:
        """Field values, tuples as lists (YAML- and JSON-ready)."""

        def plain(v: Any) -> Any:
            if isinstance(v, (tuple, list)):
                return [plain(x) for x in v]
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            return v

        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def to_yaml(self) -> str:
        """The config as YAML, readable back by :meth:`from_sources`."""
        import yaml

        return yaml.safe_dump(self.to_dict(), sort_keys=False)


def _read_yaml(path: str | Path) -> dict[str, Any]:
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path} is not valid YAML: {err}") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a mapping of field: value, not {type(data).__name__}")
    return data
