#!/usr/bin/env python3
"""Tests of scripts/api_reference.py on a small proto that has every construct the generator
renders (streaming kinds, oneof, proto3 optional, map, nested types, deprecated elements, comments
with Markdown-significant characters). Needs buf: BUF=path/to/buf python3 this-file.

scripts/ci/api_reference.sh runs it before checking docs/api.md.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import tempfile
import unittest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import api_reference  # noqa: E402

FIXTURE = """\
syntax = "proto3";

// The fixture package: units SI.
//
// Second paragraph.
package demo.v1;

import "google/protobuf/timestamp.proto";

// Does things.
service ThingService {
  // Gets a thing. Errors: NOT_FOUND when `name` is unknown.
  rpc GetThing(GetThingRequest) returns (Thing);
  // Uploads parts.
  rpc Upload(stream Part) returns (Thing);
  // Watches.
  rpc Watch(GetThingRequest) returns (stream Thing);
  rpc Chat(stream Part) returns (stream Part) {
    option deprecated = true;
  }
}

// A thing: |k| <= 10, a <mimic> tag, 2 * pi * r, [a-z]_x and _private_.
message Thing {
  // Resource name, e.g. `a|b` stays code.
  string name = 1;
  // Metres.
  optional double length_m = 2;
  repeated Part parts = 3;
  map<string, Part> by_key = 4;
  oneof source {
    // From a file.
    string file = 5;
    Inner inner = 6;
  }
  google.protobuf.Timestamp created = 7;
  int32 old = 8 [deprecated = true]; // Trailing comment.
  Inner.Kind kind = 9;

  // Nested message.
  message Inner {
    // Nested enum.
    enum Kind {
      // Not set.
      KIND_UNSPECIFIED = 0;
      KIND_A = 1;
    }
    Kind kind = 1;
  }
}

message Part {
  bytes data = 1;
}

message GetThingRequest {}

// Colours.
enum Colour {
  COLOUR_UNSPECIFIED = 0;
  // Red, - not a list.
  COLOUR_RED = 1;
}
"""


def render(proto: str) -> str:
    buf = os.environ.get("BUF", "buf")
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(tmp)
        (root / "demo" / "v1").mkdir(parents=True)
        (root / "demo" / "v1" / "demo.proto").write_text(proto)
        out = root / "fds.binpb"
        subprocess.run(
            [buf, "build", tmp, "--config", '{"version":"v2"}', "--as-file-descriptor-set",
             "--exclude-imports", "-o", f"{out}#format=binpb"],
            check=True,
        )
        with open(out, "rb") as fh:
            fds = api_reference.descriptor_pb2.FileDescriptorSet.FromString(fh.read())
    return api_reference.Reference(fds).render()


class RenderTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.md = render(FIXTURE)
        cls.lines = cls.md.splitlines()

    def assertLine(self, line: str):
        self.assertIn(line, self.lines, f"missing line:\n{line}\n--- in ---\n{self.md}")

    def test_file_comment_paragraphs(self):
        self.assertLine("The fixture package: units SI.")
        self.assertLine("Second paragraph.")

    def test_rpc_table_marks_streams(self):
        self.assertLine(
            "| [Upload](#demo.v1.ThingService.Upload) | stream [`Part`](#demo.v1.Part) "
            "| [`Thing`](#demo.v1.Thing) |")
        self.assertLine(
            "| [Watch](#demo.v1.ThingService.Watch) | [`GetThingRequest`](#demo.v1.GetThingRequest) "
            "| stream [`Thing`](#demo.v1.Thing) |")

    def test_rpc_sections(self):
        self.assertLine("rpc Chat(stream Part) returns (stream Part)")
        self.assertLine(
            "Bidirectional streaming. Request [`Part`](#demo.v1.Part), response "
            "[`Part`](#demo.v1.Part). Deprecated.")
        self.assertLine("Gets a thing. Errors: NOT_FOUND when `name` is unknown.")
        self.assertLine('<a id="demo.v1.ThingService.GetThing"></a>')

    def test_plain_text_is_escaped(self):
        self.assertLine(
            "A thing: \\|k\\| &lt;= 10, a &lt;mimic&gt; tag, 2 \\* pi \\* r, \\[a-z\\]\\_x and "
            "\\_private\\_.")

    def test_field_rows(self):
        self.assertLine("| `name` | 1 | `string` |  | Resource name, e.g. `a\\|b` stays code. |")
        self.assertLine("| `length_m` | 2 | `double` | optional | Metres. |")
        self.assertLine("| `parts` | 3 | [`Part`](#demo.v1.Part) | repeated |  |")
        self.assertLine(
            "| `by_key` | 4 | map&lt;`string`, [`Part`](#demo.v1.Part)&gt; |  |  |")
        self.assertLine("| `file` | 5 | `string` | oneof `source` | From a file. |")
        self.assertLine(
            "| `created` | 7 | [`google.protobuf.Timestamp`]"
            "(https://protobuf.dev/reference/protobuf/google.protobuf/#timestamp) |  |  |")
        self.assertLine("| `old` | 8 | `int32` | deprecated | Trailing comment. |")
        self.assertLine(
            "| `kind` | 9 | [`Thing.Inner.Kind`](#demo.v1.Thing.Inner.Kind) |  |  |")

    def test_oneof_lists_members_not_synthetic_optional(self):
        self.assertLine("Oneof `source`: at most one of `file`, `inner`.")
        self.assertNotIn("_length_m", self.md)

    def test_map_entry_has_no_section(self):
        self.assertNotIn("ByKeyEntry", self.md)

    def test_nested_types_and_enums(self):
        self.assertLine("### Thing.Inner")
        self.assertLine("### Thing.Inner.Kind")
        self.assertLine("| `KIND_UNSPECIFIED` | 0 | Not set. |")
        self.assertLine("| `COLOUR_RED` | 1 | Red, - not a list. |")

    def test_message_without_fields(self):
        i = self.lines.index("### GetThingRequest")
        self.assertIn("No fields.", self.lines[i:i + 6])

    def test_deterministic(self):
        self.assertEqual(self.md, render(FIXTURE))

    def test_anchor_for_every_link(self):
        import re

        anchors = set(re.findall(r'<a id="([^"]+)"></a>', self.md))
        targets = set(re.findall(r"\]\(#([^)]+)\)", self.md))
        self.assertTrue(targets)
        self.assertEqual(targets - anchors, set())


class EscapeTest(unittest.TestCase):
    def test_paragraph_start_is_not_markup(self):
        self.assertEqual(api_reference.block("- a\n\n# b\n\n1. c"), "\\- a\n\n\\# b\n\n1\\. c")

    def test_snake_case_untouched(self):
        self.assertEqual(api_reference.cell("hand_T_tip FAILED_PRECONDITION"),
                         "hand_T_tip FAILED_PRECONDITION")

    def test_cell_joins_lines_and_paragraphs(self):
        self.assertEqual(api_reference.cell(" one\n two\n\n three"), "one two<br><br>three")


if __name__ == "__main__":
    unittest.main(verbosity=1)
