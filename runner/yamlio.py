"""Safe YAML loading that remembers the line of every key, so errors can say ``file:LINE``."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from .errors import SpecError

Lines = dict[tuple, int]
_PLAIN_TAGS = {"tag:yaml.org,2002:map", "tag:yaml.org,2002:seq", "tag:yaml.org,2002:omap"}


def load_yaml(path: Path, label: str | None = None) -> tuple[Any, Lines]:
    """Parse ``path`` with the safe constructor only. Returns (data, lines) where ``lines`` maps a
    key path tuple (e.g. ("stages", "depth", "inputs")) to its 1-based line. Python-object tags,
    merge keys, duplicate keys and non-string keys are refused with ``label:LINE``."""
    label = label or Path(path).name
    loader = yaml.SafeLoader(Path(path).read_text())
    lines: Lines = {}

    def refuse(n: yaml.Node, what: str) -> SpecError:
        return SpecError(f"{label}:{n.start_mark.line + 1}: {what}")

    def scalar(n: yaml.Node) -> Any:
        if not isinstance(n, yaml.ScalarNode):
            raise refuse(n, "a key must be a plain scalar")
        try:
            return loader.construct_object(n, deep=True)
        except yaml.constructor.ConstructorError:
            raise refuse(n, f"YAML tag {n.tag!r} is not allowed (only plain safe YAML; remove the tag)") from None

    def conv(n: yaml.Node, p: tuple) -> Any:
        lines.setdefault(p, n.start_mark.line + 1)
        if isinstance(n, yaml.ScalarNode):
            return scalar(n)
        if n.tag not in _PLAIN_TAGS:
            raise refuse(n, f"YAML tag {n.tag!r} is not allowed (only plain safe YAML; remove the tag)")
        if isinstance(n, yaml.SequenceNode):
            return [conv(v, p + (i,)) for i, v in enumerate(n.value)]
        out: dict = {}
        for k, v in n.value:
            if k.tag == "tag:yaml.org,2002:merge":
                raise refuse(k, "YAML merge keys (<<) are not supported; write the keys out")
            key = scalar(k)
            if not isinstance(key, str):
                raise refuse(k, f"key {key!r} must be a string")
            if key in out:
                raise refuse(k, f"duplicate key {key!r}; keep one")
            lines[p + (key,)] = k.start_mark.line + 1
            out[key] = conv(v, p + (key,))
        return out

    try:
        node = loader.get_single_node()
        return (None if node is None else conv(node, ())), lines
    except yaml.YAMLError as e:   # a syntax error (tags and keys are refused above, with their line)
        mark = getattr(e, "problem_mark", None)
        raise SpecError(f"{label}:{mark.line + 1 if mark else '?'}: invalid YAML: {getattr(e, 'problem', e)}; "
                        "fix the syntax") from None
    finally:
        loader.dispose()


def line_of(lines: Lines, path: tuple) -> int | str:
    """Line of the deepest known prefix of ``path`` (or '?')."""
    p = tuple(path)
    while p and p not in lines:
        p = p[:-1]
    return lines.get(p, "?")
