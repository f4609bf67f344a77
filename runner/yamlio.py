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
    duplicate keys and non-string keys are refused with ``label:LINE``."""
    label = label or Path(path).name
    text = Path(path).read_text()
    return load_yaml_text(text, label)


def load_yaml_text(text: str, label: str) -> tuple[Any, Lines]:
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = f"{mark.line + 1}" if mark else "?"
        raise SpecError(f"{label}:{line}: invalid YAML: {getattr(e, 'problem', e)}; fix the syntax") from None
    lines: Lines = {}
    if node is None:
        loader.dispose()
        return None, lines

    def conv(n: yaml.Node, p: tuple) -> Any:
        lines.setdefault(p, n.start_mark.line + 1)
        if isinstance(n, (yaml.MappingNode, yaml.SequenceNode)) and n.tag not in _PLAIN_TAGS:
            raise SpecError(f"{label}:{n.start_mark.line + 1}: YAML tag {n.tag!r} is not allowed "
                            "(only plain safe YAML; remove the tag)")
        if isinstance(n, yaml.MappingNode):
            out: dict = {}
            for k, v in n.value:
                if k.tag == "tag:yaml.org,2002:merge":
                    raise SpecError(f"{label}:{k.start_mark.line + 1}: YAML merge keys (<<) are not supported; write the keys out")
                key = scalar(k)
                if not isinstance(key, str):
                    raise SpecError(f"{label}:{k.start_mark.line + 1}: key {key!r} must be a string")
                if key in out:
                    raise SpecError(f"{label}:{k.start_mark.line + 1}: duplicate key {key!r}; keep one")
                lines[p + (key,)] = k.start_mark.line + 1
                out[key] = conv(v, p + (key,))
            return out
        if isinstance(n, yaml.SequenceNode):
            return [conv(v, p + (i,)) for i, v in enumerate(n.value)]
        return scalar(n)

    def scalar(n: yaml.Node) -> Any:
        if not isinstance(n, yaml.ScalarNode):
            raise SpecError(f"{label}:{n.start_mark.line + 1}: a key must be a plain scalar")
        try:
            return loader.construct_object(n, deep=True)
        except yaml.constructor.ConstructorError:
            raise SpecError(f"{label}:{n.start_mark.line + 1}: YAML tag {n.tag!r} is not allowed "
                            "(only plain safe YAML; remove the tag)") from None

    try:
        return conv(node, ()), lines
    finally:
        loader.dispose()


def line_of(lines: Lines, path: tuple) -> int | str:
    """Line of the deepest known prefix of ``path`` (or '?')."""
    p = tuple(path)
    while p:
        if p in lines:
            return lines[p]
        p = p[:-1]
    return lines.get((), "?")
