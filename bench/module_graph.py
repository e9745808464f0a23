#!/usr/bin/env python3
"""Prints, per crate of the workspace, which top-level modules each module imports
(`crate::m`, `super::m` from a submodule's file), and the import cycles among them.

    python3 bench/module_graph.py            # every crate
    python3 bench/module_graph.py learner    # one crate

Exit status 1 when some crate has a cycle, so it can guard a layering. The granularity is
the crate's top-level module (`agents/td3.rs` counts as `agents`): a cycle inside one
module's own files is that module's business.
"""

import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
CRATES = ["proto", "physics", "nn", "actor", "env-server", "learner", "tests"]
# `crate::name` anywhere in code (use lines, paths in expressions), and `super::name` in a
# file one level below the crate root.
CRATE_PATH = re.compile(r"\bcrate::([a-z_][a-z0-9_]*)")
SUPER_PATH = re.compile(r"\bsuper::([a-z_][a-z0-9_]*)")
USE_GROUP = re.compile(r"\buse\s+crate::\{([^;]*)\};", re.S)


def top_module(src: pathlib.Path, path: pathlib.Path) -> str:
    rel = path.relative_to(src)
    if rel.parts[0] in ("lib.rs", "main.rs"):
        return "(root)"
    return rel.parts[0].removesuffix(".rs")


def strip_comments(text: str) -> str:
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    return re.sub(r"//[^\n]*", "", text)


def test_free(text: str) -> str:
    """The file without its `#[cfg(test)] mod tests { ... }` blocks: test code may reach
    anywhere without making a layering cycle."""
    out, i = [], 0
    for m in re.finditer(r"#\[cfg\(test\)\]\s*mod\s+\w+\s*\{", text):
        if m.start() < i:
            continue
        out.append(text[i : m.start()])
        depth, j = 1, m.end()
        while j < len(text) and depth:
            depth += {"{": 1, "}": -1}.get(text[j], 0)
            j += 1
        i = j
    out.append(text[i:])
    return "".join(out)


def crate_graph(crate: str) -> dict:
    src = ROOT / crate / "src"
    graph: dict = {}
    if not src.is_dir():
        return graph
    for path in sorted(src.rglob("*.rs")):
        if path.parts[-2] == "bin" or path.name == "tests.rs":
            continue
        me = top_module(src, path)
        text = test_free(strip_comments(path.read_text()))
        names = set(CRATE_PATH.findall(text))
        for group in USE_GROUP.findall(text):
            names.update(re.findall(r"(?:^|[,{\s])([a-z_][a-z0-9_]*)\s*(?:::|,|\}|$)", group))
        depth = len(path.relative_to(src).parts)
        if depth == 2 or (depth == 1 and path.name not in ("lib.rs", "main.rs")):
            # A file directly in a module's folder (`agents/td3.rs`): super:: is `agents`.
            pass
        if depth >= 3:
            names.update(SUPER_PATH.findall(text))
        edges = graph.setdefault(me, set())
        for name in names:
            if (src / f"{name}.rs").exists() or (src / name).is_dir():
                if name != me:
                    edges.add(name)
    return graph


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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def main() -> int:
    crates = sys.argv[1:] or CRATES
    found = False
    for crate in crates:
        graph = crate_graph(crate)
        print(f"## {crate}")
        for module in sorted(graph):
            imports = ", ".join(sorted(graph[module])) or "-"
            print(f"  {module}: {imports}")
        comps = cycles(graph)
        for comp in comps:
            print(f"  CYCLE: {' <-> '.join(comp)}")
        if not comps:
            print("  no cycle")
        found |= bool(comps)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
