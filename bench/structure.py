#!/usr/bin/env python3
"""The workspace's structure: lines per crate, the crate dependency graph, and each crate's
module imports with any import cycle between its modules.

    python3 bench/structure.py            # from the repository root
    python3 bench/structure.py --cycles   # only the cycles; exit 1 when there is one

A module is a file under a crate's src/ (`foo.rs` or `foo/mod.rs` is `foo`; `foo/bar.rs` is
`foo::bar`). An import of module A by module B is any `crate::A` path in B's non-test code
(`use` lines and paths in expressions alike); `super::` is resolved against B's own path.
Test modules (`#[cfg(test)] mod tests { … }` to the end of the file, and `tests.rs` files)
are left out: a test may import what the code it tests may not.
"""

import json
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path


def crates():
    meta = json.loads(
        subprocess.run(
            ["cargo", "metadata", "--no-deps", "--format-version", "1", "--offline"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
    )
    names = {p["name"] for p in meta["packages"]}
    out = []
    for p in sorted(meta["packages"], key=lambda p: p["name"]):
        deps = sorted(
            d["name"] for d in p["dependencies"] if d["name"] in names and d["kind"] is None
        )
        src = Path(p["manifest_path"]).parent / "src"
        out.append((p["name"], src, deps))
    return out


def module_of(src: Path, file: Path) -> str:
    parts = list(file.relative_to(src).with_suffix("").parts)
    if parts == ["main"] or parts[:1] == ["bin"]:
        return "(binary " + "/".join(parts) + ")"
    if parts[-1] in ("mod", "lib"):
        parts = parts[:-1]
    return "::".join(parts) or "(root)"


def code_without_tests(text: str) -> str:
    cut = re.search(r"#\[cfg\(test\)\]\s*mod\s+\w+\s*\{", text)
    return text[: cut.start()] if cut else text


def imports(src: Path, modules: set, file: Path) -> set:
    me = module_of(src, file)
    text = code_without_tests(file.read_text())
    text = re.sub(r"//[^\n]*", "", text)  # comments, doc comments included
    found = set()
    for m in re.finditer(r"\bcrate::((?:\w+::)*\w+)", text):
        found.add(m.group(1))
    # `super::x` from a::b is a::x; from a (a/mod.rs) it is x.
    parent = me.split("::")[:-1] if file.name != "mod.rs" else me.split("::")
    if file.name == "mod.rs":
        parent = parent[:-1]
    for m in re.finditer(r"\bsuper::((?:\w+::)*\w+)", text):
        found.add("::".join(parent + m.group(1).split("::")))
    # Brace groups: `crate::{a, b::c}`.
    for m in re.finditer(r"\bcrate::\{([^}]*)\}", text):
        for item in m.group(1).split(","):
            item = item.strip()
            if item:
                found.add(item)
    targets = set()
    for path in found:
        parts = path.split("::")
        # The longest prefix that names a module.
        for n in range(len(parts), 0, -1):
            name = "::".join(parts[:n])
            if name in modules:
                targets.add(name)
                break
    targets.discard(me)
    # A module's own submodules are its parts, not imports that can close a cycle.
    return {t for t in targets if not t.startswith(me + "::") and not me.startswith(t + "::")}


def cycles(graph: dict) -> list:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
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
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def main():
    only_cycles = "--cycles" in sys.argv[1:]
    any_cycle = False
    table = []
    for name, src, deps in crates():
        files = sorted(p for p in src.rglob("*.rs") if p.name != "tests.rs")
        lines = sum(len(p.read_text().splitlines()) for p in src.rglob("*.rs"))
        modules = {module_of(src, f) for f in files}
        graph = {module_of(src, f): imports(src, modules, f) for f in files}
        found = cycles(graph)
        any_cycle |= bool(found)
        table.append((name, lines, deps))
        if only_cycles:
            for c in found:
                print(f"{name}: cycle between {', '.join(c)}")
            continue
        print(f"## {name} ({lines} lines in src/, {len(files)} files)")
        for m in sorted(graph):
            print(f"  {m} -> {', '.join(sorted(graph[m])) or '-'}")
        print(f"  cycles: {'; '.join(' <-> '.join(c) for c in found) or 'none'}\n")
    if not only_cycles:
        print("## lines per crate, and the crates each depends on")
        print("| crate | lines | depends on |\n|---|---|---|")
        for name, lines, deps in table:
            print(f"| {name} | {lines} | {', '.join(deps) or '-'} |")
    sys.exit(1 if any_cycle else 0)


if __name__ == "__main__":
    main()
