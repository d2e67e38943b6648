#!/usr/bin/env python3
"""Renders the API reference (Markdown) from a FileDescriptorSet with source info.

    buf build --as-file-descriptor-set --exclude-imports -o api.binpb
    python3 scripts/api_reference.py api.binpb > docs/api.md

scripts/api_reference.sh runs both steps. The text of every element is its comment in the proto
files, rendered as plain text (backticks mark code); nothing is added or guessed, so an element
without a comment shows an empty description. The output depends only on the descriptors: files
in name order, elements in declaration order.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass, field

from google.protobuf import descriptor_pb2

FDP = descriptor_pb2.FieldDescriptorProto

# Field numbers of the descriptor messages, as used in SourceCodeInfo.Location.path.
FILE_PACKAGE = 2
FILE_MESSAGE = 4
FILE_ENUM = 5
FILE_SERVICE = 6
MESSAGE_FIELD = 2
MESSAGE_NESTED = 3
MESSAGE_ENUM = 4
MESSAGE_ONEOF = 8
ENUM_VALUE = 2
SERVICE_METHOD = 2

SCALAR_NAMES = {
    FDP.TYPE_DOUBLE: "double",
    FDP.TYPE_FLOAT: "float",
    FDP.TYPE_INT64: "int64",
    FDP.TYPE_UINT64: "uint64",
    FDP.TYPE_INT32: "int32",
    FDP.TYPE_FIXED64: "fixed64",
    FDP.TYPE_FIXED32: "fixed32",
    FDP.TYPE_BOOL: "bool",
    FDP.TYPE_STRING: "string",
    FDP.TYPE_BYTES: "bytes",
    FDP.TYPE_UINT32: "uint32",
    FDP.TYPE_SFIXED32: "sfixed32",
    FDP.TYPE_SFIXED64: "sfixed64",
    FDP.TYPE_SINT32: "sint32",
    FDP.TYPE_SINT64: "sint64",
}

WELL_KNOWN_DOCS = "https://protobuf.dev/reference/protobuf/google.protobuf/"


# ---- text: comments are plain text, Markdown must show them as written ----

_CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.S)
# Characters that would start emphasis, links, HTML or table cells; `_` only at a word's edge
# (GitHub's Markdown leaves snake_case alone).
_SPECIAL = re.compile(r"[\\*\[\]|<>&]|(?<![A-Za-z0-9])_|_(?![A-Za-z0-9])")
_ENTITIES = {"<": "&lt;", ">": "&gt;", "&": "&amp;"}


def _escape_plain(text: str) -> str:
    return _SPECIAL.sub(lambda m: _ENTITIES.get(m.group(0), "\\" + m.group(0)), text)


def _escape(text: str, in_table: bool) -> str:
    """Escapes text outside code spans; inside them only `|` (which would split a table row)."""
    out, pos = [], 0
    for m in _CODE_SPAN.finditer(text):
        out.append(_escape_plain(text[pos : m.start()]))
        code = m.group(0)
        out.append(code.replace("|", "\\|") if in_table else code)
        pos = m.end()
    out.append(_escape_plain(text[pos:]))
    return "".join(out)


def paragraphs(comment: str) -> list[str]:
    """Splits a comment into paragraphs (blank comment lines), each joined into one line."""
    paras, current = [], []
    for line in comment.splitlines():
        line = line.strip()
        if line:
            current.append(line)
        elif current:
            paras.append(" ".join(current))
            current = []
    if current:
        paras.append(" ".join(current))
    return paras


def block(comment: str) -> str:
    """A comment as Markdown paragraphs (outside tables)."""
    out = []
    for para in paragraphs(comment):
        text = _escape(para, in_table=False)
        # A paragraph must not start a heading, list or quote (a backslash escapes punctuation
        # only: "1\\. " for an ordered list).
        if re.match(r"[#>+-]", text):
            text = "\\" + text
        else:
            text = re.sub(r"^(\d+)([.)])(\s)", r"\1\\\2\3", text)
        out.append(text)
    return "\n\n".join(out)


def cell(comment: str) -> str:
    """A comment as one table cell."""
    return "<br><br>".join(_escape(p, in_table=True) for p in paragraphs(comment))


# ---- the model: descriptors with their comments and anchors ----


@dataclass
class Comments:
    """Leading and trailing comments by SourceCodeInfo path."""

    by_path: dict[tuple[int, ...], str] = field(default_factory=dict)

    @classmethod
    def of(cls, file: descriptor_pb2.FileDescriptorProto) -> "Comments":
        comments = cls()
        for loc in file.source_code_info.location:
            parts = [
                c.strip("\n")
                for c in (loc.leading_comments, loc.trailing_comments)
                if c.strip()
            ]
            if parts:
                comments.by_path[tuple(loc.path)] = "\n\n".join(parts)
        return comments

    def get(self, path: tuple[int, ...]) -> str:
        return self.by_path.get(path, "")


def anchor(full_name: str) -> str:
    return full_name


@dataclass
class Message:
    full_name: str  # without the leading dot
    local_name: str  # Outer.Inner within the package
    file: str
    proto: descriptor_pb2.DescriptorProto
    path: tuple[int, ...]


@dataclass
class Enum:
    full_name: str
    local_name: str
    file: str
    proto: descriptor_pb2.EnumDescriptorProto
    path: tuple[int, ...]


class Reference:
    def __init__(self, fds: descriptor_pb2.FileDescriptorSet):
        self.files = sorted(fds.file, key=lambda f: f.name)
        self.comments = {f.name: Comments.of(f) for f in self.files}
        self.messages: list[Message] = []
        self.enums: list[Enum] = []
        for f in self.files:
            prefix = f.package + "." if f.package else ""
            for i, m in enumerate(f.message_type):
                self._add_message(f.name, prefix, "", m, (FILE_MESSAGE, i))
            for i, e in enumerate(f.enum_type):
                self._add_enum(f.name, prefix, "", e, (FILE_ENUM, i))
        self.by_name = {m.full_name: m for m in self.messages}
        # Package-local names (Outer.Inner) of the messages and enums, shown in links.
        self.local_names = {t.full_name: t.local_name for t in [*self.messages, *self.enums]}

    def _add_message(self, file, prefix, outer, m, path):
        local = outer + m.name
        self.messages.append(Message(prefix + local, local, file, m, path))
        for i, n in enumerate(m.nested_type):
            self._add_message(file, prefix, local + ".", n, path + (MESSAGE_NESTED, i))
        for i, e in enumerate(m.enum_type):
            self._add_enum(file, prefix, local + ".", e, path + (MESSAGE_ENUM, i))

    def _add_enum(self, file, prefix, outer, e, path):
        local = outer + e.name
        self.enums.append(Enum(prefix + local, local, file, e, path))

    # -- types --

    def type_link(self, type_name: str) -> str:
        """A message or enum type as a link: to its section, or to protobuf's docs."""
        name = type_name.lstrip(".")
        if name in self.local_names:
            return self._link_any(name)
        if name.startswith("google.protobuf."):
            kebab = re.sub(r"(?<!^)(?=[A-Z])", "-", name.rsplit(".", 1)[-1]).lower()
            return f"[`{name}`]({WELL_KNOWN_DOCS}#{kebab})"
        return f"`{name}`"

    def field_type(self, f: descriptor_pb2.FieldDescriptorProto) -> str:
        if f.type in (FDP.TYPE_MESSAGE, FDP.TYPE_GROUP, FDP.TYPE_ENUM):
            entry = self.map_entry(f)
            if entry is not None:
                key, value = entry.field[0], entry.field[1]
                return f"map&lt;{self.field_type(key)}, {self.field_type(value)}&gt;"
            return self.type_link(f.type_name)
        return f"`{SCALAR_NAMES[f.type]}`"

    def map_entry(self, f):
        if f.label != FDP.LABEL_REPEATED or f.type != FDP.TYPE_MESSAGE:
            return None
        m = self.by_name.get(f.type_name.lstrip("."))
        if m is not None and m.proto.options.map_entry:
            return m.proto
        return None

    # -- rendering --

    def render(self) -> str:
        out: list[str] = []
        w = out.append
        services = [(f, i, s) for f in self.files for i, s in enumerate(f.service)]
        messages = [m for m in self.messages if not m.proto.options.map_entry]
        packages = sorted({f.package for f in self.files})
        w("# API reference")
        w("")
        w("<!-- Generated by scripts/api_reference.py from the proto files; do not edit. -->")
        w("")
        w(
            "Generated from the comments in `proto/` (package "
            + ", ".join(f"`{p}`" for p in packages)
            + "). Do not edit: change the proto comments and regenerate with"
            " `bash scripts/api_reference.sh`."
        )
        w("")
        w("- [Files](#files)")
        w("- [Services](#services): " + ", ".join(
            f"[{s.name}](#{anchor(self._qual(f, s.name))})" for f, _, s in services))
        w(f"- [Messages](#messages) ({len(messages)})")
        w(f"- [Enums](#enums) ({len(self.enums)})")
        w("")

        w('<a id="files"></a>')
        w("")
        w("## Files")
        for f in self.files:
            w("")
            w(f"### `{f.name}`")
            desc = block(self.comments[f.name].get((FILE_PACKAGE,)))
            if desc:
                w("")
                w(desc)
            rows = [
                ("Services", [self._qual(f, s.name) for s in f.service]),
                ("Messages", [m.full_name for m in messages if m.file == f.name]),
                ("Enums", [e.full_name for e in self.enums if e.file == f.name]),
            ]
            for title, names in rows:
                if names:
                    w("")
                    w(f"{title}: " + ", ".join(self._link_any(n) for n in names) + ".")

        w("")
        w('<a id="services"></a>')
        w("")
        w("## Services")
        for f, i, s in services:
            self._service(w, f, s, (FILE_SERVICE, i))

        w("")
        w('<a id="messages"></a>')
        w("")
        w("## Messages")
        for m in messages:
            self._message(w, m)

        w("")
        w('<a id="enums"></a>')
        w("")
        w("## Enums")
        for e in self.enums:
            self._enum(w, e)
        w("")
        return "\n".join(out)

    @staticmethod
    def _qual(f, name: str) -> str:
        return (f.package + "." if f.package else "") + name

    @staticmethod
    def _proto_name(f, type_name: str) -> str:
        """A type as the proto file names it: package-local in its own package, else in full."""
        name = type_name.lstrip(".")
        prefix = f.package + "."
        return name[len(prefix):] if f.package and name.startswith(prefix) else name

    def _link_any(self, full_name: str) -> str:
        local = self.local_names.get(full_name, full_name.rsplit(".", 1)[-1])
        return f"[`{local}`](#{anchor(full_name)})"

    def _heading(self, w, level: int, full_name: str, title: str, file: str | None):
        w("")
        w(f'<a id="{anchor(full_name)}"></a>')
        w("")
        w(f"{'#' * level} {title}")
        if file is not None:
            w("")
            w(f"`{full_name}` in `{file}`")

    def _service(self, w, f, s, path):
        comments = self.comments[f.name]
        full = self._qual(f, s.name)
        self._heading(w, 3, full, s.name, f.name)
        desc = block(comments.get(path))
        if desc:
            w("")
            w(desc)
        w("")
        w("| RPC | Request | Response |")
        w("| --- | --- | --- |")
        for m in s.method:
            req = ("stream " if m.client_streaming else "") + self.type_link(m.input_type)
            resp = ("stream " if m.server_streaming else "") + self.type_link(m.output_type)
            w(f"| [{m.name}](#{anchor(full + '.' + m.name)}) | {req} | {resp} |")
        for j, m in enumerate(s.method):
            self._heading(w, 4, full + "." + m.name, f"{s.name}.{m.name}", None)
            w("")
            req = ("stream " if m.client_streaming else "") + self._proto_name(f, m.input_type)
            resp = ("stream " if m.server_streaming else "") + self._proto_name(f, m.output_type)
            w("```proto")
            w(f"rpc {m.name}({req}) returns ({resp})")
            w("```")
            w("")
            kinds = {
                (False, False): "Unary",
                (True, False): "Client streaming",
                (False, True): "Server streaming",
                (True, True): "Bidirectional streaming",
            }[(m.client_streaming, m.server_streaming)]
            w(f"{kinds}. Request {self.type_link(m.input_type)}, "
              f"response {self.type_link(m.output_type)}."
              + (" Deprecated." if m.options.deprecated else ""))
            desc = block(comments.get(path + (SERVICE_METHOD, j)))
            if desc:
                w("")
                w(desc)

    def _message(self, w, m: Message):
        comments = self.comments[m.file]
        self._heading(w, 3, m.full_name, m.local_name, m.file)
        desc = block(comments.get(m.path))
        if desc:
            w("")
            w(desc)
        if m.proto.options.deprecated:
            w("")
            w("Deprecated.")
        real_oneofs = {
            f.oneof_index
            for f in m.proto.field
            if f.HasField("oneof_index") and not f.proto3_optional
        }
        if not m.proto.field:
            w("")
            w("No fields.")
            return
        w("")
        w("| Field | Number | Type | Label | Description |")
        w("| --- | --- | --- | --- | --- |")
        for j, f in enumerate(m.proto.field):
            if self.map_entry(f) is not None:
                label = ""
            elif f.label == FDP.LABEL_REPEATED:
                label = "repeated"
            elif f.proto3_optional:
                label = "optional"
            elif f.HasField("oneof_index") and f.oneof_index in real_oneofs:
                label = f"oneof `{m.proto.oneof_decl[f.oneof_index].name}`"
            elif f.label == FDP.LABEL_REQUIRED:
                label = "required"
            else:
                label = ""
            if f.options.deprecated:
                label = (label + ", " if label else "") + "deprecated"
            desc = cell(comments.get(m.path + (MESSAGE_FIELD, j)))
            w(f"| `{f.name}` | {f.number} | {self.field_type(f)} | {label} | {desc} |")
        for k in sorted(real_oneofs):
            o = m.proto.oneof_decl[k]
            members = ", ".join(
                f"`{f.name}`" for f in m.proto.field
                if f.HasField("oneof_index") and f.oneof_index == k)
            w("")
            text = f"Oneof `{o.name}`: at most one of {members}."
            desc = block(comments.get(m.path + (MESSAGE_ONEOF, k)))
            w(text + (" " + desc if desc else ""))

    def _enum(self, w, e: Enum):
        comments = self.comments[e.file]
        self._heading(w, 3, e.full_name, e.local_name, e.file)
        desc = block(comments.get(e.path))
        if desc:
            w("")
            w(desc)
        w("")
        w("| Value | Number | Description |")
        w("| --- | --- | --- |")
        for j, v in enumerate(e.proto.value):
            desc = cell(comments.get(e.path + (ENUM_VALUE, j)))
            if v.options.deprecated:
                desc = "Deprecated. " + desc
            w(f"| `{v.name}` | {v.number} | {desc} |")


def main(argv: list[str]) -> int:
    if len(argv) not in (2, 3):
        print("usage: api_reference.py DESCRIPTOR_SET [OUTPUT.md]", file=sys.stderr)
        return 2
    with open(argv[1], "rb") as fh:
        fds = descriptor_pb2.FileDescriptorSet.FromString(fh.read())
    if not any(f.HasField("source_code_info") for f in fds.file):
        print("api_reference.py: the descriptor set has no source info (comments); build it"
              " without --exclude-source-info", file=sys.stderr)
        return 1
    text = Reference(fds).render()
    if len(argv) == 3:
        with open(argv[2], "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
