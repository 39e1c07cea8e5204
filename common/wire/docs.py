"""docs/keys.md's message tables, rendered from the declarations in :mod:`common.wire.schema`.

``python -m common.wire.docs --markdown`` prints every table; ``--write`` puts them into docs/keys.md
between its ``<!-- messages:KIND -->`` markers. tests/wire/test_messages.py fails when the file and the
declarations disagree.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import types
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import msgspec

from common.wire import schema

# --------------------------------------------------------------------------------------------- JSON


def type_text(tp: Any) -> str:
    """A field's type as docs/keys.md writes it."""
    tp, metas = schema.annotations_of(tp)
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        parts = [a for a in get_args(tp) if a is not type(None)]
        return " \\| ".join(type_text(a) for a in parts) + " \\| null"
    if origin is Literal:
        return " \\| ".join(f'`"{a}"`' for a in get_args(tp))
    if origin is dict:
        key, value = get_args(tp)
        return f"map {type_text(key)} → {type_text(value)}"
    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        return "map"
    ge = next((m.ge for m in metas if m.ge is not None), None)
    gt = next((m.gt for m in metas if m.gt is not None), None)
    le = next((m.le for m in metas if m.le is not None), None)
    pattern = any(m.pattern for m in metas)
    name = {int: "int", float: "float", bool: "bool", str: "str"}.get(tp, getattr(tp, "__name__", str(tp)))
    if pattern:
        return "str (name)"
    if tp is int and ge == 0:
        return "int ≥ 0"
    if tp is float and ge == 0.0 and le == 1.0:
        return "float in [0, 1]"
    if tp is float and gt == 0.0:
        return "float > 0"
    return name


def _description(tp: Any) -> str:
    _, metas = schema.annotations_of(tp)
    return next((m.description for m in reversed(metas) if m.description), "")


def _rows(cls: type[msgspec.Struct], prefix: str = "") -> list[str]:
    hints = get_type_hints(cls, include_extras=True)
    out = []
    for name in cls.__struct_fields__:
        tp = hints[name]
        out.append(f"| `{prefix}{name}` | {type_text(tp)} | {_description(tp)} |")
    return out


def _nested(cls: type[msgspec.Struct]) -> list[type[msgspec.Struct]]:
    """The Struct types inside ``cls``'s fields (as themselves or as map values), in field order."""
    found: list[type[msgspec.Struct]] = []
    for tp in get_type_hints(cls).values():
        for arg in (tp, *get_args(tp)):
            if isinstance(arg, type) and issubclass(arg, msgspec.Struct) and arg not in found:
                found.append(arg)
    return found


def table(cls: type[msgspec.Struct]) -> str:
    """The markdown table of one message; the summary's nested maps follow, each with its own table."""
    lines = ["| field | type | meaning |", "|---|---|---|", *_rows(cls)]
    lines += _added(sorted(getattr(cls, "added", ()), key=cls.__struct_fields__.index), "")
    for inner in _nested(cls):
        where = ", ".join(f"`{n}`" for n, tp in get_type_hints(cls).items() if inner in (tp, *get_args(tp)))
        lines += ["", f"{where}: {(inner.__doc__ or '').strip()}", ""]
        lines += ["| field | type | meaning |", "|---|---|---|", *_rows(inner, ".")]
        lines += _added(optional_fields(inner), ".")
    return "\n".join(lines)


def optional_fields(cls: type[msgspec.Struct]) -> list[str]:
    """The fields of a nested map that a reader tolerates missing (added within schema version 1)."""
    return [f.name for f in msgspec.structs.fields(cls) if not f.required]


def _added(names: Iterable[str], prefix: str) -> list[str]:
    listed = ", ".join(f"`{prefix}{n}`" for n in names)
    if not listed:
        return []
    return ["", f"Added within schema version 1 (a message may leave them out: defaults apply): {listed}."]


# --------------------------------------------------------------------------------------------- msgpack


def _bounds(lo: int | str | None, hi: int | str | None) -> str:
    if hi is None:
        return " ≥ 0" if lo == 0 else "" if lo is None else f" ≥ {lo}"
    return f" in [{0 if lo is None else lo}, {hi}]"


def scalar_text(f: schema.Scalar) -> str:
    """A msgpack field's type as docs/keys.md writes it."""
    if f.type == "int":
        return f"int{_bounds(f.lo, f.hi)}"
    if f.type == "mode":
        return '`"train"` \\| `"eval"`'
    if f.type == "str":
        return f"str, ≤ {f.hi} characters"
    if f.type == "hex":
        return f"str, ≤ {f.hi} lowercase hex digits"
    if f.type == "floats":
        return f"list of {f.lo}-{f.hi} float \\| null"
    if f.type == "sequences":
        return f"list of {f.lo}-{f.hi} maps"
    if f.type == "arrays":
        return f"map name → array ({f.lo}-{f.hi} of them)"
    return {"name": "str (name)"}.get(f.type, f.type)


def array_text(a: schema.Array) -> str:
    return f"{a.dtype} `[{', '.join(str(d) for d in a.shape)}]`"


def _binary_rows(message: schema.Binary, prefix: str) -> list[str]:
    rows = ["| field | type | meaning |", "|---|---|---|"]
    for f in message.fields:
        text = array_text(f) if isinstance(f, schema.Array) else scalar_text(f)
        rows.append(f"| `{prefix}{f.name}` | {text} | {f.doc} |")
    added = ", ".join(
        f"`{prefix}{f.name}` (`{json.dumps(f.default)}`)"
        for f in message.fields
        if isinstance(f, schema.Scalar) and f.added
    )
    if added:
        rows += [
            "",
            f"Added within schema version 1 (a message may leave them out: defaults apply): {added}.",
        ]
    return rows


def _symbols(message: schema.Binary) -> list[str]:
    used: list[str] = []
    for f in message.fields:
        terms = f.shape if isinstance(f, schema.Array) else (f.lo, f.hi)
        for term in terms:
            m = re.match(r"[A-Z]", term) if isinstance(term, str) else None
            if m and m.group() not in used:
                used.append(m.group())
        if isinstance(f, schema.Scalar) and f.items is not None:
            used += [s for s in _symbols(f.items) if s not in used]
    return used


def binary_table(message: schema.Binary) -> str:
    """The markdown table of one msgpack message; the maps of a list of maps follow with their own."""
    lines = _binary_rows(message, "")
    for f in message.fields:
        if isinstance(f, schema.Scalar) and f.items is not None:
            lines += ["", f"`{f.name}`: each one {f.items.title}:", "", *_binary_rows(f.items, ".")]
    if used := _symbols(message):
        lines += ["", "Where " + "; ".join(f"{s} = {schema.DIMS[s]}" for s in used) + "."]
    return "\n".join(lines)


def markdown() -> dict[str, str]:
    """kind -> its generated table."""
    return {cls.kind: table(cls) for cls in schema.JSON_MESSAGES} | {
        m.kind: binary_table(m) for m in schema.BINARY_MESSAGES
    }


_MARKER = re.compile(r"(<!-- messages:(\w+) -->\n)(.*?)(<!-- /messages:\2 -->)", re.S)


def render_keys_md(text: str) -> str:
    """``text`` (docs/keys.md) with every generated table between its markers rewritten."""
    tables = markdown()
    seen: set[str] = set()

    def put(m: re.Match[str]) -> str:
        kind = m.group(2)
        if kind not in tables:
            raise KeyError(f"docs/keys.md: no message of kind {kind!r} for its marker")
        seen.add(kind)
        return f"{m.group(1)}{tables[kind]}\n{m.group(4)}"

    out = _MARKER.sub(put, text)
    if missing := sorted(set(tables) - seen):
        raise KeyError(f"docs/keys.md: no markers for {missing}")
    return out


KEYS_MD = Path(__file__).resolve().parents[2] / "docs" / "keys.md"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m common.wire.docs", description=__doc__.split("\n")[0])
    parser.add_argument("--markdown", action="store_true", help="print every generated table")
    parser.add_argument("--write", action="store_true", help=f"rewrite the tables in {KEYS_MD}")
    args = parser.parse_args(argv)
    if args.write:
        KEYS_MD.write_text(render_keys_md(KEYS_MD.read_text()))
    else:
        for kind, text in markdown().items():
            print(f"## {kind}\n\n{text}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
