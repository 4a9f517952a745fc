"""Command-line options generated from a frozen config dataclass, so no default is written twice.

:func:`add_config_arguments` adds one ``--field-name`` option per dataclass field,
typed from the field's annotation, defaulting to the field's default and
documented by the field's entry in the class docstring's ``Attributes:`` section
(Google style); :func:`config_from_args` builds the config from the parsed
namespace, turning the ``ValueError`` of its ``__post_init__`` into an argparse
error (exit status 2) that names the option::

    parser = argparse.ArgumentParser()
    add_config_arguments(parser, TrainConfig, exclude=("command",))
    parser.add_argument("--resume", action="store_true")  # not a config field: a plain option
    args = parser.parse_args()
    cfg = config_from_args(TrainConfig, args, parser=parser)

Supported annotations (anything else raises ``TypeError`` naming the field, so
exclude it and add a plain option):

- ``int``, ``float``, ``str``: ``--name VALUE``;
- ``bool``: ``--name`` / ``--no-name`` (``argparse.BooleanOptionalAction``);
- ``Literal[...]`` of ints, floats or strs (one type): ``choices``;
- ``tuple[T, ...]`` (any length) or ``tuple[T, T]`` (that length), ``T`` int, float or
  str: one comma-separated value, ``--weights 1,2.5``;
- ``X | None`` (``Optional[X]``) of any of the above but ``bool``: also accepts ``none``
  (any case) for ``None``.

A field without a default is a required option (or a required positional).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import shlex
import sys
import tempfile
import types
import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

__all__ = [
    "add_config_arguments",
    "config_from_args",
    "docstring_attributes",
    "parse_config",
    "script_command",
    "writable_file",
    "writable_folder",
]

#: The fields each parser got from :func:`add_config_arguments`, by config class: field -> option string
#: (``None`` for a positional). :func:`config_from_args` uses it to name the option in an error.
_REGISTERED: weakref.WeakKeyDictionary[argparse.ArgumentParser, dict[type, dict[str, str | None]]] = (
    weakref.WeakKeyDictionary()
)

_SCALARS: tuple[type, ...] = (int, float, str)
_Config = TypeVar("_Config")
_NONE_WORD = "none"


def docstring_attributes(cls: type) -> dict[str, str]:
    """The entries of the Google-style ``Attributes:`` section of ``cls``'s docstring.

    Args:
        cls: Any class; its docstring is read with :func:`inspect.getdoc` (so an undocumented
            subclass inherits its base's).

    Returns:
        ``{name: text}`` with each entry's lines joined by single spaces, in docstring
        order; empty if there is no such section.
    """
    doc = inspect.getdoc(cls) or ""
    out: dict[str, str] = {}
    lines = doc.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return out
    header_indent = _indent(lines[start])
    entry_indent: int | None = None
    current: str | None = None
    for line in lines[start + 1 :]:
        if not line.strip():
            continue  # blank lines inside the section (between entries) carry nothing
        indent = _indent(line)
        if indent <= header_indent:
            break  # the next section (or text) at the header's level ends this one
        if entry_indent is None:
            entry_indent = indent
        match = re.match(r"(\w+)(?:\s*\([^)]*\))?:\s*(.*)", line.strip())
        if indent == entry_indent and match:
            current = match.group(1)
            out[current] = match.group(2)
        elif current is not None and indent > entry_indent:
            out[current] = f"{out[current]} {line.strip()}".strip()
    return out


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def _plain(text: str) -> str:
    """Docstring markup as terminal text: ````x```` -> ``x``, ``:class:`~a.B``` -> ``B``."""
    text = re.sub(r":\w+:`~([^`]*?)`", lambda m: m.group(1).rsplit(".", 1)[-1], text)
    text = re.sub(r":\w+:`([^`]*?)`", r"\1", text)
    return text.replace("``", "")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _is_optional(hint: Any) -> tuple[bool, Any]:
    """``(True, X)`` for ``X | None`` / ``Optional[X]``, else ``(False, hint)``."""
    if get_origin(hint) in (Union, types.UnionType):
        args = [a for a in get_args(hint) if a is not type(None)]
        if len(args) == len(get_args(hint)) - 1 and len(args) == 1:
            return True, args[0]
    return False, hint


def _scalar_parser(kind: type, what: str) -> Callable[[str], Any]:
    """A converter ``str -> kind`` whose failures read as argparse errors."""

    def parse(text: str) -> Any:
        try:
            return kind(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid {what} value: {text!r}") from None

    return parse


def _converter(name: str, hint: Any) -> tuple[Callable[[str], Any] | None, list[Any] | None, str | None]:
    """``(type, choices, metavar)`` for a non-bool annotation; ``TypeError`` for an unsupported one."""
    optional, inner = _is_optional(hint)
    origin = get_origin(inner)
    base: Callable[[str], Any]
    choices: list[Any] | None = None
    metavar: str | None = None
    if inner in _SCALARS:
        base = _scalar_parser(inner, inner.__name__)
    elif origin is Literal:
        values = list(get_args(inner))
        kinds = {type(v) for v in values}
        if len(kinds) != 1 or next(iter(kinds)) not in _SCALARS:
            raise TypeError(f"field {name!r}: Literal values must all be int, float or str, got {values!r}")
        base = _scalar_parser(next(iter(kinds)), next(iter(kinds)).__name__)
        choices = values
    elif origin is tuple:
        args = get_args(inner)
        variadic = len(args) == 2 and args[1] is Ellipsis
        items = args[:1] if variadic else args
        if not items or len(set(items)) != 1 or items[0] not in _SCALARS:
            raise TypeError(f"field {name!r}: tuples must hold int, float or str, got {hint!r}")
        base = _tuple_parser(items[0], None if variadic else len(items))
        metavar = f"{items[0].__name__.upper()},..." if variadic else ",".join([items[0].__name__.upper()] * len(items))
    else:
        raise TypeError(f"field {name!r}: cannot make an option for {hint!r}; exclude it and add a plain argument")
    if not optional:
        return base, choices, metavar

    def parse_optional(text: str) -> Any:
        return None if text.strip().lower() == _NONE_WORD else base(text)

    return parse_optional, (None if choices is None else [*choices, None]), metavar


def _tuple_parser(kind: type, length: int | None) -> Callable[[str], tuple[Any, ...]]:
    item = _scalar_parser(kind, kind.__name__)

    def parse(text: str) -> tuple[Any, ...]:
        # An empty string is the empty tuple (a trailing comma would be a typo, so it is not skipped).
        values = () if not text.strip() else tuple(item(part) for part in _split_top_level(text))
        if length is not None and len(values) != length:
            raise argparse.ArgumentTypeError(f"expected {length} comma-separated values, got {len(values)}: {text!r}")
        return values

    return parse


def _split_top_level(text: str) -> list[str]:
    """``text`` split at the commas outside brackets and quotes: ``"a=(1, 2),b='x,y'"`` -> ``["a=(1, 2)", "b='x,y'"]``.

    Inside a quoted string (``'...'`` or ``"..."``, a backslash escaping the next character)
    brackets and commas are text.

    Raises:
        argparse.ArgumentTypeError: unbalanced brackets or an unclosed quote.
    """
    parts, start = [], 0
    pairs = {")": "(", "]": "[", "}": "{"}
    stack: list[str] = []
    quote = ""
    escaped = False
    for i, ch in enumerate(text):
        if quote:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch in "([{":
            stack.append(ch)
        elif ch in pairs:
            if not stack or stack.pop() != pairs[ch]:
                raise argparse.ArgumentTypeError(f"unbalanced {ch!r} in {text!r}")
        elif ch == "," and not stack:
            parts.append(text[start:i])
            start = i + 1
    if quote:
        raise argparse.ArgumentTypeError(f"unclosed quote {quote} in {text!r}")
    if stack:
        raise argparse.ArgumentTypeError(f"unclosed {stack[-1]!r} in {text!r}")
    parts.append(text[start:])
    return parts


def _show(value: Any) -> str:
    """A default as the user would type it."""
    if value is None:
        return _NONE_WORD
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value)


def _default(f: dataclasses.Field[Any]) -> tuple[bool, Any]:
    if f.default is not dataclasses.MISSING:
        return True, f.default
    if f.default_factory is not dataclasses.MISSING:
        return True, f.default_factory()
    return False, None


def add_config_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    config_cls: type,
    *,
    exclude: Iterable[str] = (),
    positional: Iterable[str] = (),
    flags: Mapping[str, Sequence[str]] | None = None,
    choices: Mapping[str, Sequence[Any]] | None = None,
    parsers: Mapping[str, Callable[[str], Any]] | None = None,
) -> None:
    """Add one option per init field of the dataclass ``config_cls`` to ``parser``.

    Each option's ``dest`` is the field name, its default the field's default (a
    field without one is required), its help the field's ``Attributes:`` docstring
    entry plus the default. See the module docstring for the supported types.

    Args:
        parser: The parser (or argument group) to add to. For a group, pass the
            parser itself to :func:`config_from_args`.
        config_cls: A dataclass (frozen or not).
        exclude: Fields to leave out (they keep their default, or the caller passes
            them to :func:`config_from_args`).
        positional: Fields to add as positional arguments instead (``nargs="?"`` if
            they have a default); not ``bool`` fields.
        flags: Option strings that replace ``--field-name`` for some fields, e.g.
            ``{"env_id": ("--env", "--env-id")}`` (the first is shown in usage).
        choices: Allowed values for some fields beyond what the annotation says
            (e.g. the registered env ids for a ``str`` field).
        parsers: A parser that replaces the annotation's for some non-``bool`` fields, e.g.
            ``{"out": writable_folder}`` (it returns the field's value or raises
            ``argparse.ArgumentTypeError``, which argparse reports under the option's name).

    Raises:
        TypeError: ``config_cls`` is not a dataclass, or a field's annotation is not
            supported (exclude it and add a plain option).
        ValueError: ``exclude``, ``positional``, ``flags``, ``choices`` or ``parsers`` name a
            field that does not exist, or a positional ``bool``.
    """
    if not (isinstance(config_cls, type) and dataclasses.is_dataclass(config_cls)):
        raise TypeError(f"config_cls must be a dataclass type, got {config_cls!r}")
    exclude, positional = set(exclude), set(positional)
    flags, choices, parsers = dict(flags or {}), dict(choices or {}), dict(parsers or {})
    fields = [f for f in dataclasses.fields(config_cls) if f.init]
    names = {f.name for f in fields}
    named = (
        ("exclude", exclude),
        ("positional", positional),
        ("flags", flags),
        ("choices", choices),
        ("parsers", parsers),
    )
    for what, given in named:
        unknown = set(given) - names
        if unknown:
            raise ValueError(f"{what} names unknown {config_cls.__name__} fields {sorted(unknown)}")
    hints = get_type_hints(config_cls)
    docs = docstring_attributes(config_cls)
    registered: dict[str, str | None] = {}
    for f in fields:
        if f.name in exclude:
            continue
        hint = hints[f.name]
        has_default, default = _default(f)
        doc = _plain(docs.get(f.name, ""))
        shown = f" (default: {_show(default)})" if has_default else ""
        help_text = (doc + shown).strip().replace("%", "%%")  # argparse %-formats help strings
        option_strings = list(flags.get(f.name, (_flag(f.name),)))
        if hint is bool:
            if f.name in positional:
                raise ValueError(f"bool field {f.name!r} cannot be positional")
            action = parser.add_argument(
                *option_strings,
                dest=f.name,
                action=argparse.BooleanOptionalAction,
                default=default if has_default else None,
                required=not has_default,
            )
            action.help = help_text  # set after construction: some Pythons append their own default text
            registered[f.name] = option_strings[0]
            continue
        kind, allowed, metavar = _converter(f.name, hint)
        kind = parsers.get(f.name, kind)
        if f.name in choices:
            extra = list(choices[f.name])
            allowed = extra if allowed is None else [v for v in allowed if v in extra]
        kwargs: dict[str, Any] = {"type": kind, "help": help_text}
        if allowed is not None:
            kwargs["choices"] = allowed
        if metavar is not None:
            kwargs["metavar"] = metavar
        if f.name in positional:
            if has_default:
                kwargs.update(nargs="?", default=default)
            parser.add_argument(f.name, **kwargs)
            registered[f.name] = None
        else:
            kwargs.update(dest=f.name, default=default if has_default else None, required=not has_default)
            parser.add_argument(*option_strings, **kwargs)
            registered[f.name] = option_strings[0]
    root = parser if isinstance(parser, argparse.ArgumentParser) else None
    if root is not None:
        _REGISTERED.setdefault(root, {})[config_cls] = registered


def config_from_args(
    config_cls: type,
    namespace: argparse.Namespace,
    *,
    parser: argparse.ArgumentParser | None = None,
    **values: Any,
) -> Any:
    """Build ``config_cls`` from a parsed namespace.

    Every init field that is an attribute of ``namespace`` is taken from it (so a
    plain option whose ``dest`` is a field name counts too); ``values`` override
    or add fields (those excluded from the options, or computed by the caller).

    Args:
        config_cls: The dataclass given to :func:`add_config_arguments`.
        namespace: ``parser.parse_args()``'s result.
        parser: If given, a ``ValueError`` of the constructor (``__post_init__``
            validation) becomes ``parser.error`` (usage on stderr, exit status 2),
            prefixed ``argument --field-name:`` when the message names exactly one
            field that has an option.
        **values: Field values that take precedence over the namespace.

    Returns:
        The config instance.

    Raises:
        ValueError: From the constructor, when no ``parser`` is given.
        SystemExit: Status 2 on such an error when a ``parser`` is given.
        TypeError: ``values`` names a field that does not exist.
    """
    fields = [f for f in dataclasses.fields(config_cls) if f.init]
    names = {f.name for f in fields}
    unknown = set(values) - names
    if unknown:
        raise TypeError(f"{config_cls.__name__} has no fields {sorted(unknown)}")
    kwargs = {f.name: getattr(namespace, f.name) for f in fields if hasattr(namespace, f.name)}
    kwargs.update(values)
    try:
        return config_cls(**kwargs)
    except ValueError as err:
        if parser is None:
            raise
        parser.error(_error_message(str(err), _REGISTERED.get(parser, {}).get(config_cls, {}), names))


def parse_config(
    config_cls: type[_Config],
    argv: Sequence[str] | None,
    *,
    doc: str | None,
    parsers: Mapping[str, Callable[[str], Any]] | None = None,
) -> _Config:
    """A script's whole command line: one option per field of ``config_cls``, parsed from ``argv``.

    Args:
        config_cls: The script's frozen config dataclass.
        argv: The arguments (``None``: ``sys.argv[1:]``).
        doc: The script's module docstring; its first paragraph is the ``--help`` description.
        parsers: Per-field converters, as for :func:`add_config_arguments`.

    Returns:
        The config instance.

    Raises:
        SystemExit: Status 2 on a bad argument or a value ``__post_init__`` refuses, naming the option.
    """
    parser = argparse.ArgumentParser(
        description=(doc or "").split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_arguments(parser, config_cls, parsers=parsers)
    config: _Config = config_from_args(config_cls, parser.parse_args(argv), parser=parser)
    return config


def script_command(script: str, argv: Sequence[str] | None) -> str:
    """The shell command that reruns ``script`` with ``argv`` (``None``: ``sys.argv[1:]``), for a run's record.

    Args:
        script: The script's path as a user types it, e.g. ``"scripts/benchmark_vector_env.py"``.
        argv: The arguments it was given.
    """
    return shlex.join(["python", script, *(sys.argv[1:] if argv is None else argv)])


def _error_message(message: str, registered: Mapping[str, str | None], names: Iterable[str]) -> str:
    """Prefix ``argument --flag:`` when the message names exactly one field, argparse's own style."""
    named = [n for n in names if re.search(rf"(?<![\w-]){re.escape(n)}(?![\w-])", message)]
    if len(named) == 1 and named[0] in registered:
        option = registered[named[0]]
        return f"argument {option if option is not None else named[0]}: {message}"
    return message


def writable_folder(text: str) -> str:
    """An argparse type: ``text`` if it names a folder this process can write (or create) files in.

    The folder need not exist yet; its nearest existing ancestor must be a folder a file
    can be created in (probed by creating and removing a temporary file, so a read-only
    folder or file system is caught whoever runs it).

    Raises:
        argparse.ArgumentTypeError: ``text`` (or an ancestor) is a file, or the folder is not writable.
    """
    problem = _folder_problem(Path(text))
    if problem:
        raise argparse.ArgumentTypeError(f"{text!r}: {problem}")
    return text


def writable_file(text: str) -> str:
    """An argparse type: ``text`` if it names a file this process can write (create, or append to).

    Raises:
        argparse.ArgumentTypeError: ``text`` is a folder, its folder is not writable
            (as :func:`writable_folder`), or the file exists and cannot be opened for writing.
    """
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder; give a file in it, e.g. {path / 'records.jsonl'}")
    problem = _folder_problem(path.parent)
    if problem:
        raise argparse.ArgumentTypeError(f"{text!r}: {problem}")
    if path.exists():
        try:
            with path.open("r+b"):
                pass
        except OSError as err:
            raise argparse.ArgumentTypeError(f"{text!r}: cannot write it ({err.strerror})") from None
    return text


def _folder_problem(path: Path) -> str | None:
    """Why no file can be written in the folder ``path`` (created if missing), or ``None``."""
    if path.exists() and not path.is_dir():
        return f"{path} is a file, not a folder"
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is a file, not a folder"
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as err:
        return f"cannot write in {existing} ({err.strerror})"
    return None
