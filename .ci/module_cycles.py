#!/usr/bin/env python3
"""Import cycles between the crate's modules, and the layer order of ARCHITECTURE.md (exit 1
if a cycle or an upward use is found).

For every folder module P, its children are the nodes and A -> B is an edge when code in A
(or below it) names something in B (or below it), through `crate::...`, `super::...` or
`self::...` paths, re-exports resolved (`pub use child::Name` in a `mod.rs` makes
`parent::Name` a use of `child`). Comments and `#[cfg(test)]` test modules are left out:
tests may reach anywhere. Printed: the edges between the top-level modules, then every
cycle found at any level. Then the top-level edges against the layer table of
ARCHITECTURE.md ("## Layers": one line per layer, its modules first, top to bottom): a
module may use modules on its own line (without cycles) or on a line above, never below;
a top-level module missing from the table is an error too.

Usage: python3 .ci/module_cycles.py [src] [ARCHITECTURE.md]
"""

import re
import sys
from pathlib import Path

SRC = Path(sys.argv[1] if len(sys.argv) > 1 else "src")
MAP = Path(sys.argv[2] if len(sys.argv) > 2 else SRC.parent / "ARCHITECTURE.md")


def layer_table(path: Path) -> dict:
    """Top-level module name -> its line (0 = top) in the first code block of "## Layers"."""
    text = path.read_text()
    section = text.split("\n## Layers", 1)[1]
    block = section.split("```", 2)[1]
    layers = {}
    line_no = 0
    for line in block.splitlines():
        if not line.strip() or line.startswith(" "):
            continue  # a continuation of the description column
        names = re.split(r"\s{2,}", line.strip(), maxsplit=1)[0]
        names = re.sub(r"\(.*?\)", "", names)
        for name in re.split(r"[,\s]+", names):
            if name:
                layers[name] = line_no
        line_no += 1
    return layers


def module_of(path: Path) -> tuple:
    rel = path.relative_to(SRC).with_suffix("")
    parts = list(rel.parts)
    if parts == ["lib"]:
        return ()
    if parts[-1] == "mod":
        parts = parts[:-1]
    return tuple(parts)


def strip(text: str) -> str:
    """Code only: no comments, no string contents, no `#[cfg(test)]` modules."""
    text = re.sub(r"//[^\n]*", "", text)
    text = re.sub(r'"(?:\\.|[^"\\])*"', '""', text)
    out, i = [], 0
    for m in re.finditer(r"#\[cfg\(test\)\]\s*(pub(\(crate\))?\s+)?mod\s+\w+\s*\{", text):
        if m.start() < i:
            continue
        out.append(text[i : m.start()])
        depth, j = 1, m.end()
        while depth and j < len(text):
            depth += {"{": 1, "}": -1}.get(text[j], 0)
            j += 1
        i = j
    out.append(text[i:])
    return "".join(out)


files = {}
for p in sorted(SRC.rglob("*.rs")):
    if p == SRC / "main.rs":
        continue  # the binary, not the library
    files[module_of(p)] = strip(p.read_text())
modules = set(files)

# Names a module re-exports from one of its children: (module, name) -> child module.
reexports = {}
for mod, text in files.items():
    for m in re.finditer(r"pub(?:\([^)]*\))?\s+use\s+([\w:]+)(?:::\{([^}]*)\}|::(\w+))\s*;", text):
        base = m.group(1).split("::")
        if base[0] in ("crate", "super", "self"):
            continue
        child = mod + (base[0],)
        names = m.group(2).split(",") if m.group(2) else [m.group(3)]
        if child in modules:
            for n in names:
                n = n.strip().split(" as ")[-1].strip()
                if n:
                    reexports[(mod, n)] = child


def resolve(mod: tuple, path: list) -> tuple:
    """The module a path names (its longest module prefix, re-exports followed)."""
    if path[0] == "crate":
        cur, rest = (), path[1:]
    elif path[0] in ("super", "self"):
        cur, rest = mod, path
        while rest and rest[0] in ("super", "self"):
            if rest[0] == "super":
                cur = cur[:-1]
            rest = rest[1:]
    else:
        return None
    while rest and cur + (rest[0],) in modules:
        cur, rest = cur + (rest[0],), rest[1:]
    while rest and (cur, rest[0]) in reexports:
        cur, rest = reexports[(cur, rest[0])], rest[1:]
    return cur


uses = {m: set() for m in modules}
for mod, text in files.items():
    # Paths, including the items of grouped imports: `use crate::a::{b, c::d}`.
    for m in re.finditer(r"\b((?:crate|super|self)(?:::\w+)*)(?:::\{([^}]*)\})?", text):
        base = m.group(1).split("::")
        targets = [base]
        if m.group(2):
            targets = [base + [t.strip() for t in item.split("::") if t.strip()]
                       for item in m.group(2).split(",") if item.strip()]
            targets = [t for t in targets if t != base]
        for t in targets:
            t = [x for x in t if x != "*"]
            target = resolve(mod, t)
            if target is not None:
                uses[mod].add(target)


def under(a: tuple, b: tuple) -> bool:
    return a[: len(b)] == b


cycles = []
top_edges = None
for parent in sorted(modules, key=len):
    children = sorted(m for m in modules if len(m) == len(parent) + 1 and under(m, parent))
    if len(children) < 2:
        continue
    edges = {c: set() for c in children}
    for src_mod, targets in uses.items():
        a = next((c for c in children if under(src_mod, c)), None)
        if a is None:
            continue
        for t in targets:
            b = next((c for c in children if under(t, c)), None)
            if b is not None and b != a:
                edges[a].add(b)
    if parent == ():
        top_edges = edges
    # Tarjan's strongly connected components.
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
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
                comps.append(comp)

    for c in children:
        if c not in index:
            visit(c)
    for comp in comps:
        names = sorted("::".join(c) for c in comp)
        detail = [f"{'::'.join(a)} -> {'::'.join(b)}"
                  for a in comp for b in sorted(edges[a]) if b in comp]
        cycles.append(f"in crate::{'::'.join(parent) or ''}: {', '.join(names)} ({'; '.join(detail)})")

print("top-level module dependencies:")
for a in sorted(top_edges):
    print(f"  {'::'.join(a):<10} -> {', '.join(sorted('::'.join(b) for b in top_edges[a])) or '-'}")
layers = layer_table(MAP)
upward = []
for a in sorted(top_edges):
    name = "::".join(a)
    if name not in layers:
        upward.append(f"{name} is not in the layer table of {MAP}")
        continue
    for b in sorted(top_edges[a]):
        target = "::".join(b)
        if target not in layers:
            upward.append(f"{target} is not in the layer table of {MAP}")
        elif layers[target] > layers[name]:
            upward.append(f"{name} (line {layers[name] + 1}) uses {target} (line {layers[target] + 1}, below it)")
if upward:
    print(f"{len(upward)} use(s) against the layer order of {MAP}:")
    for u in sorted(set(upward)):
        print("  " + u)
if cycles:
    print(f"{len(cycles)} import cycle(s):")
    for c in cycles:
        print("  " + c)
if cycles or upward:
    sys.exit(1)
print(f"no import cycles among {len(modules)} modules; every top-level use follows the "
      f"layer order of {MAP} ({len(layers)} modules on {len(set(layers.values()))} lines)")
