#!/usr/bin/env python3
"""The layer rule of DESIGN.md section 1, checked on the `use crate::` graph of src/.

Builds one graph node per source file and one edge per path a file names (`use crate::...`,
`use super::...`, inline `crate::a::b` paths; `handmodel::` in the binary's main.rs), resolved to
the file that defines it, following `pub use` re-exports of a module's `mod.rs`. Code after a
file's first `#[cfg(test)]` is left out: tests may reach across. Fails on
  - a cycle between files, and
  - an import of a module of a higher layer (the table below; ARCHITECTURE.md explains it).

`python3 scripts/ci/layers.py` checks; `--print` also prints the module graph; `--selftest`
runs the check on scratch trees.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

# Top-level modules of src/ by layer, lowest first. A file may import its own top-level module and
# modules of lower layers only. Each core module has a layer of its own, so the core reads top to
# bottom in this order.
LAYERS: list[tuple[str, list[str]]] = [
    ("kinematics", ["kinematics"]),
    ("domain", ["domain"]),
    ("calibration", ["calibration"]),
    ("progress", ["progress"]),
    ("sessions", ["sessions"]),
    ("store", ["store"]),
    ("service", ["service"]),
    ("wiring", ["config", "telemetry", "net"]),
    ("api", ["api"]),
    ("client", ["client"]),
    ("entry", ["startup", "cli", "main", "lib"]),
]

ROOT = Path(__file__).resolve().parents[2]
SRC = Path(os.environ.get("LAYERS_SRC", ROOT / "src"))


def selftest() -> int:
    """The check on scratch trees: a clean one passes, a cycle and an import up a layer fail."""
    import subprocess
    import tempfile

    cases = {
        "clean": ({"lib.rs": "pub mod kinematics; pub mod store;", "kinematics/mod.rs": "pub mod a;\npub use a::X;",
                   "kinematics/a.rs": "pub struct X;", "store/mod.rs": "use crate::kinematics::X;"}, 0),
        "file cycle": ({"lib.rs": "", "kinematics/mod.rs": "", "kinematics/a.rs": "use super::b::Y;",
                        "kinematics/b.rs": "use crate::kinematics::a::X;"}, 1),
        "up a layer": ({"lib.rs": "", "kinematics/mod.rs": "use crate::store::Repo;", "store/mod.rs": ""}, 1),
        "test code may reach up": ({"lib.rs": "", "store/mod.rs": "",
                                    "kinematics/mod.rs": "#[cfg(test)]\nmod tests { use crate::store::Repo; }"}, 0),
    }
    failed = 0
    for label, (files, want) in cases.items():
        with tempfile.TemporaryDirectory() as tmp:
            for rel, text in files.items():
                path = Path(tmp) / rel
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(text + "\n")
            (Path(tmp) / "main.rs").write_text("fn main() {}\n")
            got = subprocess.run([sys.executable, __file__], env={"LAYERS_SRC": tmp}, capture_output=True).returncode
        ok = got == want
        failed += not ok
        print(f"layers self-test {label}: exit {got}, expected {want}: {'ok' if ok else 'WRONG'}")
    return 1 if failed else 0


def module_of(path: Path) -> tuple[str, ...]:
    rel = path.relative_to(SRC).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "mod":
        parts.pop()
    if parts in (["lib"],):
        return ()
    return tuple(parts)


def strip(text: str) -> str:
    """The file's code without tests, comments and string contents."""
    cut = re.search(r"^\s*#\[cfg\(test\)\]", text, re.M)
    if cut:
        text = text[: cut.start()]
    text = re.sub(r'r#*"(?:.|\n)*?"#*', '""', text)
    text = re.sub(r'"(?:\\.|[^"\\])*"', '""', text)
    text = re.sub(r"//[^\n]*", "", text)
    text = re.sub(r"/\*(?:.|\n)*?\*/", "", text)
    return text


def expand(tree: str) -> list[str]:
    """`a::{b, c::{d, e}}` -> [a::b, a::c::d, a::c::e] (aliases and globs dropped)."""
    tree = re.sub(r"\s+", "", tree)
    depth, start, items = 0, 0, []
    brace = tree.find("{")
    if brace < 0:
        return [re.sub(r"as\w+$", "", tree.split(" as ")[0])] if tree else []
    prefix, inner = tree[:brace], tree[brace + 1 : tree.rfind("}")]
    for i, ch in enumerate(inner):
        if ch == "{":
            depth += 1
        elif ch == "}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(inner[start:i])
            start = i + 1
    items.append(inner[start:])
    out = []
    for item in items:
        for sub in expand(item):
            out.append((prefix + sub) if sub not in ("", "self") else prefix.rstrip(":"))
    return out


def clean(path: str) -> list[str]:
    path = re.split(r"as(?=[A-Za-z_])", path)[0] if "as" in path and "::" in path else path
    return [p for p in path.split("::") if p and p != "*"]


class Tree:
    def __init__(self) -> None:
        self.files: dict[tuple[str, ...], Path] = {}
        for f in sorted(SRC.rglob("*.rs")):
            if f.name == "main.rs" or "bin" in f.relative_to(SRC).parts:
                continue
            self.files[module_of(f)] = f
        self.main = SRC / "main.rs"
        self.reexports: dict[tuple[str, ...], dict[str, tuple[str, ...]]] = {}
        for module, f in self.files.items():
            names: dict[str, tuple[str, ...]] = {}
            for m in re.finditer(r"\bpub(?:\([^)]*\))?\s+use\s+([^;]+);", strip(f.read_text())):
                for p in expand(m.group(1)):
                    segs = self.absolute(module, clean(p), is_mod_file=f.name in ("mod.rs", "lib.rs"))
                    if segs:
                        names[segs[-1]] = tuple(segs)
            self.reexports[module] = names

    def absolute(self, module: tuple[str, ...], segs: list[str], is_mod_file: bool) -> list[str] | None:
        """Crate-absolute segments of a path written in `module`, or None for an external crate."""
        if not segs:
            return None
        head = segs[0]
        if head in ("crate", "handmodel"):
            return segs[1:]
        base = list(module)
        if head == "self":
            return base + segs[1:]
        if head == "super":
            rest = segs
            while rest and rest[0] == "super":
                base = base[:-1]
                rest = rest[1:]
            return base + rest
        # A relative path naming a submodule (`pub use chart::render` in a mod.rs).
        if is_mod_file and tuple(base + [head]) in self.files:
            return base + segs
        return None

    def resolve(self, segs: list[str], seen: int = 0) -> tuple[str, ...] | None:
        """The module (file) that defines the item at `segs`."""
        best: tuple[str, ...] = ()
        for i in range(1, len(segs) + 1):
            if tuple(segs[:i]) in self.files:
                best = tuple(segs[:i])
            else:
                break
        if not best:
            return None
        rest = segs[len(best) :]
        if rest and seen < 8:
            target = self.reexports.get(best, {}).get(rest[0])
            if target is not None and list(target) != segs:
                deeper = self.resolve(list(target) + rest[1:], seen + 1)
                if deeper is not None:
                    return deeper
        return best

    def imports(self, module: tuple[str, ...], f: Path) -> set[tuple[str, ...]]:
        code = strip(f.read_text())
        is_mod = f.name in ("mod.rs", "lib.rs")
        paths: list[list[str]] = []
        for m in re.finditer(r"\b(pub(?:\([^)]*\))?\s+)?use\s+([^;]+);", code):
            for p in expand(m.group(2)):
                segs = clean(p)
                # A module's facade (`pub use child::Item` in its mod.rs) is not a dependency of
                # the module's own code; the files that use the item get the edge to the child.
                if m.group(1) and is_mod and segs and tuple(list(module) + [segs[0]]) in self.files:
                    continue
                paths.append(segs)
        code = re.sub(r"\b(?:pub(?:\([^)]*\))?\s+)?use\s+[^;]+;", "", code)
        for m in re.finditer(r"\b(?:crate|handmodel|super)(?:::[A-Za-z_]\w*)+", code):
            paths.append(clean(m.group(0)))
        out = set()
        for p in paths:
            segs = self.absolute(module, p, is_mod)
            if segs is None:
                continue
            target = self.resolve(segs)
            if target is not None and target != module and target != ():
                out.add(target)
        return out


def layer_index() -> dict[str, int]:
    return {top: i for i, (_, tops) in enumerate(LAYERS) for top in tops}


def cycles(graph: dict[tuple[str, ...], set[tuple[str, ...]]]) -> list[list[tuple[str, ...]]]:
    """Strongly connected components with more than one file (Tarjan)."""
    index: dict = {}
    low: dict = {}
    stack: list = []
    on: set = set()
    found: list = []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def name(module: tuple[str, ...]) -> str:
    return "::".join(module) or "lib"


def main() -> int:
    if "--selftest" in sys.argv:
        return selftest()
    tree = Tree()
    graph = {m: tree.imports(m, f) for m, f in tree.files.items()}
    graph[("main",)] = tree.imports(("main",), tree.main)
    layers = layer_index()
    problems = []
    for src, targets in sorted(graph.items()):
        top = src[0] if src else "lib"
        if top not in layers:
            problems.append(f"src/{name(src)}: top-level module {top!r} has no layer in scripts/ci/layers.py")
            continue
        for dst in sorted(targets):
            dst_top = dst[0]
            if dst_top == top or dst_top not in layers:
                continue
            if layers[dst_top] > layers[top]:
                problems.append(
                    f"{name(src)} imports {name(dst)}: layer {LAYERS[layers[top]][0]!r} may not import "
                    f"the higher layer {LAYERS[layers[dst_top]][0]!r}"
                )
    for comp in cycles(graph):
        problems.append("import cycle between files: " + " -> ".join(name(m) for m in comp))
    if "--print" in sys.argv:
        edges: dict[tuple[str, str], int] = {}
        for src, targets in graph.items():
            for dst in targets:
                a, b = (src[0] if src else "lib"), dst[0]
                if a != b:
                    edges[(a, b)] = edges.get((a, b), 0) + 1
        for (a, b), n in sorted(edges.items()):
            print(f"{a} -> {b} ({n} files)")
    files = len(graph)
    edge_count = sum(len(t) for t in graph.values())
    if problems:
        print("\n".join(problems), file=sys.stderr)
        print(f"layers: {len(problems)} problems in {files} files, {edge_count} imports", file=sys.stderr)
        return 1
    print(f"layers: {files} files, {edge_count} imports, no cycle, no import up a layer")
    return 0


if __name__ == "__main__":
    sys.exit(main())
