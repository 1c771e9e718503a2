"""Safe reading of scene files: regular files only, bounded size, bounded YAML, no duplicates.

:func:`read_scene_yaml` is what :func:`needle_planner.core.scene.load_scene` (and through it the
CLI and the nodes) uses to turn a path into plain Python data. It refuses, by name and with a
one-line message that never quotes the file's content:

- anything but a regular file (directory, FIFO, character device such as ``/dev/zero``,
  socket), checked with ``os.stat`` before opening and again on the open descriptor, which is
  opened non-blocking so a FIFO swapped in between cannot block;
- a file larger than :data:`~.work_bounds.MAX_SCENE_FILE_BYTES` (at most that many bytes are
  ever read);
- text that is not UTF-8 or not YAML (the message gives the line and column);
- a document with more than :data:`~.work_bounds.MAX_YAML_NODES` nodes *counting every alias
  expanded* (an alias adds the stored size of its anchor, so a "billion laughs" bomb is refused
  after composing only its literal nodes), collections nested deeper than
  :data:`~.work_bounds.MAX_YAML_DEPTH`, or a recursive alias (``&r [*r, *r]``);
- a mapping with the same key twice (YAML says keys are unique; PyYAML silently keeps the
  last), named by its key path.

The YAML is parsed with libyaml when available (PyYAML's C parser) and composed by PyYAML's
composer with the counts above added; only the safe tags are constructed.
"""

from __future__ import annotations

import errno
import os
import pathlib
import stat
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.events import AliasEvent, ScalarEvent
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode
from yaml.resolver import Resolver

from needle_planner.core.errors import InvalidSceneError, bounded_repr
from needle_planner.core.work_bounds import (
    MAX_SCENE_FILE_BYTES,
    MAX_YAML_DEPTH,
    MAX_YAML_NODES,
    SceneTooLargeError,
)

try:  # libyaml's parser: about 3x faster than the pure-Python one
    from yaml._yaml import CParser as _Parser
except ImportError:  # pragma: no cover - PyYAML without libyaml
    from yaml.parser import Parser as _Parser  # type: ignore[assignment]
    from yaml.reader import Reader as _Reader
    from yaml.scanner import Scanner as _Scanner
else:
    _Reader = _Scanner = None  # type: ignore[assignment,misc]

_FILE_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def _kind(mode: int) -> str:
    for test, name in _FILE_KINDS:
        if test(mode):
            return name
    return "not a regular file"


class _YamlLimitError(Exception):
    """Raised inside the composer; turned into an :class:`InvalidSceneError` by the reader."""

    def __init__(self, key_path: str, reason: str, line: int | None, too_large: bool) -> None:
        super().__init__(reason)
        self.key_path = key_path
        self.reason = reason
        self.line = line
        self.too_large = too_large


class _BoundedComposer(Composer):
    """PyYAML's composer, counting expanded nodes and depth and refusing duplicate keys."""

    def __init__(self) -> None:
        super().__init__()
        self._expanded: dict[int, int] = {}  # id(node) -> size with aliases expanded
        self._open: set[int] = set()  # ids of collections being composed (for recursion)
        self._total = 0
        self._path: list[str] = []

    # -- helpers -------------------------------------------------------------------------
    def _key_path(self) -> str:
        parts = self._path
        if len(parts) > 8:  # a deep nesting: the first levels and the depth, one short line
            parts = [*parts[:6], f"[...{len(parts) - 6} more levels]"]
        out = ""
        for part in parts:
            out = out + part if part.startswith("[") or not out else f"{out}.{part}"
        return out or "<scene>"

    def _fail(self, reason: str, event: Any, too_large: bool = False) -> None:
        mark = getattr(event, "start_mark", None)
        line = None if mark is None else mark.line + 1
        raise _YamlLimitError(self._key_path(), reason, line, too_large)

    def _add(self, size: int, event: Any) -> None:
        self._total += size
        if self._total > MAX_YAML_NODES:
            self._fail(
                f"the YAML document has more than {MAX_YAML_NODES} nodes with aliases "
                "expanded (alias bomb or oversized scene)", event, too_large=True,
            )

    # -- composer hooks -----------------------------------------------------------------
    def compose_document(self) -> Node:
        node = super().compose_document()
        self._expanded.clear()
        self._open.clear()
        return node

    def compose_node(self, parent: Node | None, index: Any) -> Node:
        if self.check_event(AliasEvent):
            event = self.peek_event()
            anchor = event.anchor
            node = self.anchors.get(anchor)
            if node is not None and id(node) in self._open:
                self.get_event()
                self._fail(f"recursive alias *{anchor} (an anchor used inside itself)", event)
            if node is not None:
                self._add(self._expanded.get(id(node), 1), event)
            return super().compose_node(parent, index)
        if len(self._path) > MAX_YAML_DEPTH:
            self._fail(f"collections nested deeper than {MAX_YAML_DEPTH} levels",
                       self.peek_event(), too_large=True)
        if self.check_event(ScalarEvent):
            event = self.peek_event()
            self._add(1, event)
            node = super().compose_node(parent, index)
            self._expanded[id(node)] = 1
            return node
        return super().compose_node(parent, index)

    def compose_sequence_node(self, anchor: str | None) -> Node:
        start_event = self.get_event()
        tag = start_event.tag
        if tag is None or tag == "!":
            tag = self.resolve(SequenceNode, None, start_event.implicit)
        node = SequenceNode(tag, [], start_event.start_mark, None,
                            flow_style=start_event.flow_style)
        if anchor is not None:
            self.anchors[anchor] = node
        start = self._total
        self._add(1, start_event)
        self._open.add(id(node))
        index = 0
        while not self.check_event(yaml.SequenceEndEvent):
            self._path.append(f"[{index}]")
            node.value.append(self.compose_node(node, index))
            self._path.pop()
            index += 1
        end_event = self.get_event()
        node.end_mark = end_event.end_mark
        self._open.discard(id(node))
        self._expanded[id(node)] = self._total - start
        return node

    def compose_mapping_node(self, anchor: str | None) -> Node:
        start_event = self.get_event()
        tag = start_event.tag
        if tag is None or tag == "!":
            tag = self.resolve(MappingNode, None, start_event.implicit)
        node = MappingNode(tag, [], start_event.start_mark, None,
                           flow_style=start_event.flow_style)
        if anchor is not None:
            self.anchors[anchor] = node
        start = self._total
        self._add(1, start_event)
        self._open.add(id(node))
        seen: set[tuple[str, str]] = set()
        while not self.check_event(yaml.MappingEndEvent):
            key_event = self.peek_event()
            self._path.append("?")
            item_key = self.compose_node(node, None)
            self._path.pop()
            name = item_key.value if isinstance(item_key, ScalarNode) else "?"
            if isinstance(item_key, ScalarNode) and item_key.tag != "tag:yaml.org,2002:merge":
                ident = (item_key.tag, item_key.value)
                if ident in seen:
                    self._path.append(str(name))
                    self._fail(f"duplicate key {str(name)[:40]!r} (YAML keys must be unique)",
                               key_event)
                seen.add(ident)
            self._path.append(str(name)[:40])
            item_value = self.compose_node(node, item_key)
            self._path.pop()
            node.value.append((item_key, item_value))
        end_event = self.get_event()
        node.end_mark = end_event.end_mark
        self._open.discard(id(node))
        self._expanded[id(node)] = self._total - start
        return node


if _Reader is None:

    class _BoundedLoader(_Parser, _BoundedComposer, SafeConstructor, Resolver):
        """libyaml parser + bounded composer + safe constructor."""

        def __init__(self, stream: str) -> None:
            _Parser.__init__(self, stream)
            _BoundedComposer.__init__(self)
            SafeConstructor.__init__(self)
            Resolver.__init__(self)

    # CParser implements composition in C; the bounded Python composer must win
    for _name in ("compose_document", "compose_node", "compose_sequence_node",
                  "compose_mapping_node", "compose_scalar_node", "get_single_node",
                  "check_node", "get_node"):
        setattr(_BoundedLoader, _name, getattr(_BoundedComposer, _name))
else:  # pragma: no cover - PyYAML without libyaml

    class _BoundedLoader(_Reader, _Scanner, _Parser, _BoundedComposer,  # type: ignore[no-redef]
                         SafeConstructor, Resolver):
        """Pure-Python reader, scanner and parser + bounded composer + safe constructor."""

        def __init__(self, stream: str) -> None:
            _Reader.__init__(self, stream)
            _Scanner.__init__(self)
            _Parser.__init__(self)
            _BoundedComposer.__init__(self)
            SafeConstructor.__init__(self)
            Resolver.__init__(self)


def _where(p: pathlib.Path) -> str:
    """`` (scene file P)`` when the error's shown value would shorten the path, else ``""``."""
    return "" if bounded_repr(str(p)) == repr(str(p)) else f" (scene file {p})"


def _file_error(
    p: pathlib.Path, reason: str, cls: type[InvalidSceneError] = InvalidSceneError
) -> InvalidSceneError:
    """A ``<file>`` error whose message names the path in full (the value may be shortened)."""
    return cls("<file>", str(p), f"{reason}{_where(p)}")


def _read_bytes(p: pathlib.Path) -> bytes:
    """At most ``MAX_SCENE_FILE_BYTES`` bytes of a regular file, never blocking."""
    try:
        st = os.stat(p)
    except OSError as exc:
        raise _file_error(p, f"cannot read scene file: {exc.strerror or exc}") from None
    except ValueError:  # an embedded NUL byte
        raise _file_error(p, "cannot read scene file: the path contains a NUL byte") from None
    if not stat.S_ISREG(st.st_mode):
        raise _file_error(p, f"not a regular file ({_kind(st.st_mode)})")
    if st.st_size > MAX_SCENE_FILE_BYTES:
        raise _file_error(p, f"{st.st_size} bytes, more than the limit of "
                          f"{MAX_SCENE_FILE_BYTES}", SceneTooLargeError)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(p, flags)
    except OSError as exc:
        raise _file_error(p, f"cannot read scene file: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)  # the file may have been replaced since the stat above
        if not stat.S_ISREG(st.st_mode):
            raise _file_error(p, f"not a regular file ({_kind(st.st_mode)})")
        chunks: list[bytes] = []
        total = 0
        while total <= MAX_SCENE_FILE_BYTES:
            try:
                chunk = os.read(fd, MAX_SCENE_FILE_BYTES + 1 - total)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                raise _file_error(
                    p, f"cannot read scene file: {exc.strerror or exc}") from None
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    finally:
        os.close(fd)
    if total > MAX_SCENE_FILE_BYTES:
        raise _file_error(p, f"more than the limit of {MAX_SCENE_FILE_BYTES} bytes",
                          SceneTooLargeError)
    return b"".join(chunks)


def _yaml_reason(exc: yaml.YAMLError) -> str:
    """One line from a PyYAML error: the problem and where (never the quoted source)."""
    problem = getattr(exc, "problem", None) or getattr(exc, "context", None)
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    text = str(problem) if problem else type(exc).__name__
    text = " ".join(text.split())[:100]
    if mark is not None:
        text += f" at line {mark.line + 1}, column {mark.column + 1}"
    return text


def parse_scene_yaml(text: str, source: str | os.PathLike[str] = "<text>") -> Any:
    """Parse scene YAML text with the bounds of this module (see the module docstring).

    Parameters
    ----------
    text : str
        The document.
    source : str or PathLike
        Where the text came from (a path), named in every error.

    Returns
    -------
    Any
        The plain Python data (``None`` for an empty document).

    Raises
    ------
    InvalidSceneError
        Not YAML, more than one document, a recursive alias or a duplicate key (key path
        ``<file>``, or the key path of the duplicate); :class:`~.work_bounds.SceneTooLargeError`
        for too many nodes or too deep a nesting.
    """
    src = pathlib.Path(source)
    loader = None
    try:
        loader = _BoundedLoader(text)
        return loader.get_single_data()
    except _YamlLimitError as exc:
        where = f" at line {exc.line}" if exc.line is not None else ""
        cls = SceneTooLargeError if exc.too_large else InvalidSceneError
        raise cls(exc.key_path, str(src), f"{exc.reason}{where}{_where(src)}") from None
    except yaml.YAMLError as exc:
        raise _file_error(src, f"not valid YAML: {_yaml_reason(exc)}") from None
    except RecursionError:  # pragma: no cover - the depth limit comes first
        raise _file_error(src, "YAML nested too deeply", SceneTooLargeError) from None
    finally:
        if loader is not None:
            loader.dispose()


def read_scene_yaml(path: str | os.PathLike[str]) -> Any:
    """Read a scene file safely and parse it (see the module docstring for every refusal).

    Parameters
    ----------
    path : str or PathLike
        The scene file.

    Returns
    -------
    Any
        The plain Python data of the document.

    Raises
    ------
    InvalidSceneError
        Key path ``<file>`` (or the key path inside the document) with a one-line reason; the
        value shown is the path, never the file's content.
    """
    p = pathlib.Path(path)
    raw = _read_bytes(p)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _file_error(p, f"not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    data = parse_scene_yaml(text, p)
    if data is None:
        raise _file_error(p, "the scene file is empty")
    return data
