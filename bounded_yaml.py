"""YAML from files people edit, read within bounds: size, UTF-8, nesting, expanded size, keys.

`yaml.safe_load` alone will recurse until Python's stack runs out on deep nesting, expand an
anchor bomb into billions of elements for whoever walks the result, and accept keys of any type.
Here each of those is a `YamlInputError` naming the file and what is wrong (and where: the byte
offset of a bad byte, the key path of a bad key), found before anything walks the document. So is
a value of a type JSON does not have (a `!!set`, `!!binary`, an unquoted date).
"""

from __future__ import annotations

import reprlib
from pathlib import Path

import yaml

MAX_BYTES = 1 << 20
MAX_DEPTH = 32
MAX_NODES = 100_000  # elements after alias expansion

_OPEN = (
    yaml.BlockMappingStartToken,
    yaml.BlockSequenceStartToken,
    yaml.FlowMappingStartToken,
    yaml.FlowSequenceStartToken,
)
_CLOSE = (yaml.BlockEndToken, yaml.FlowMappingEndToken, yaml.FlowSequenceEndToken)
_SHORT = reprlib.Repr()
_SHORT.maxstring = _SHORT.maxother = 60
_SHORT.maxlist = _SHORT.maxdict = _SHORT.maxtuple = _SHORT.maxset = 4
_SHORT.maxlevel = 2


MERGE_TAG = "tag:yaml.org,2002:merge"
# What a configuration holds: JSON's types. `!!set`, `!!binary`, `!!omap` and unquoted dates build
# sets, bytes, tuples and datetimes that no schema here means.
PLAIN_TYPES = (str, int, float, bool, type(None), list, dict)


class _UniqueKeyLoader(yaml.SafeLoader):
    """safe_load, except that a key given twice in one mapping is an error, not "the last wins".
    Merge keys keep YAML's meaning: `{<<: *base, cadence: reset}` overrides the merged cadence."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            own = [(k, v) for k, v in node.value if k.tag != MERGE_TAG]
            self.flatten_mapping(node)
            seen = set()
            for key_node, _ in own:
                key = self.construct_object(key_node, deep=deep)
                try:
                    duplicate = key in seen
                except TypeError:
                    duplicate = False  # unhashable: the base class reports it
                if duplicate:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping",
                        node.start_mark,
                        f"key {key!r} given twice",
                        key_node.start_mark,
                    )
                if not isinstance(key, (list, dict)):
                    seen.add(key)
        return super().construct_mapping(node, deep=deep)


class YamlInputError(ValueError):
    """The file is not YAML this program can read; the message names the file and the place."""


def clip(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def short(value, limit: int = 80) -> str:
    """A value for an error message: at most `limit` characters, cheap for any size of value."""
    return clip(_SHORT.repr(value), limit)


def read_yaml(
    path: Path, max_bytes: int = MAX_BYTES, max_depth: int = MAX_DEPTH, max_nodes: int = MAX_NODES
) -> object:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(max_bytes + 1)
    except OSError as exc:
        raise YamlInputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if len(raw) > max_bytes:
        raise YamlInputError(f"{path}: larger than {max_bytes} bytes; not a configuration file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise YamlInputError(
            f"{path}: not UTF-8: byte 0x{raw[exc.start]:02x} at offset {exc.start} ({exc.reason})"
        ) from None
    try:
        depth = 0
        for token in yaml.scan(text, Loader=yaml.SafeLoader):  # the scanner is iterative
            if isinstance(token, _OPEN):
                depth += 1
                if depth > max_depth:
                    mark = token.start_mark
                    raise YamlInputError(
                        f"{path}: line {mark.line + 1}: nested deeper than {max_depth} levels"
                    )
            elif isinstance(token, _CLOSE):
                depth -= 1
        doc = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise YamlInputError(f"{path}: not valid YAML: {clip(' '.join(str(exc).split()), 300)}") from None
    _check_tree(path, doc, max_nodes)
    return doc


def _check_tree(path: Path, doc, max_nodes: int) -> None:
    """Every mapping key is a string, and the document, aliases expanded, is at most `max_nodes`."""
    stack: list[tuple[object, str]] = [(doc, "")]
    seen = 0
    while stack:
        node, where = stack.pop()
        seen += 1
        if seen > max_nodes:
            raise YamlInputError(f"{path}: more than {max_nodes} elements once aliases are expanded")
        if not isinstance(node, PLAIN_TYPES):
            at = f" at {where}" if where else ""
            raise YamlInputError(
                f"{path}: a {type(node).__name__}{at} ({short(node)}); a configuration holds strings, "
                "numbers, booleans, lists and mappings (quote a date, write a set as a list)"
            )
        if isinstance(node, dict):
            for key, value in node.items():
                if not isinstance(key, str):
                    at = f"{where}: " if where else ""
                    raise YamlInputError(f"{path}: {at}key {short(key)} is not a string")
                stack.append((value, f"{where}.{key}" if where else key))
        elif isinstance(node, list):
            stack.extend((v, f"{where}[{i}]") for i, v in enumerate(node))


def read_yaml_mapping(path: Path, required: tuple[str, ...] = ()) -> dict:
    """`read_yaml` of a file whose top level must be a mapping holding the `required` keys."""
    doc = read_yaml(path)
    if not isinstance(doc, dict):
        raise YamlInputError(f"{path}: expected a mapping at the top level, got {short(doc)}")
    missing = [k for k in required if k not in doc]
    if missing:
        raise YamlInputError(f"{path}: missing key {missing[0]!r}")
    return doc
