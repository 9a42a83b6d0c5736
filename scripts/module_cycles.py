#!/usr/bin/env python3
"""Fails when a module of a workspace crate imports, through `crate::`, a module that imports
it back (directly or around a longer loop). A module is a top-level file or folder of the
crate's `src/`; `super::` and paths inside one module do not count. Usage: module_cycles.py
[CRATE_DIR ...] (default: every folder beside Cargo.toml with a src/lib.rs or src/main.rs)."""
import os
import re
import sys


def modules(src):
    out = {}
    for root, _, files in os.walk(src):
        for name in files:
            if not name.endswith(".rs"):
                continue
            path = os.path.join(root, name)
            rel = os.path.relpath(path, src)
            top = rel.split(os.sep)[0]
            top = top[:-3] if top.endswith(".rs") else top
            if top in ("lib", "main"):
                continue
            out.setdefault(top, []).append(path)
    return out


def edges(mods):
    graph = {m: set() for m in mods}
    for m, paths in mods.items():
        for path in paths:
            text = open(path, encoding="utf-8").read()
            # Drop comments (doc links name modules without importing them).
            text = re.sub(r"//[^\n]*", "", text)
            for hit in re.finditer(r"crate::\{([^}]*)\}|crate::(\w+)", text):
                names = hit.group(1).split(",") if hit.group(1) else [hit.group(2)]
                for name in names:
                    target = name.strip().split("::")[0]
                    if target in graph and target != m:
                        graph[m].add(target)
    return graph


def cycles(graph):
    found, state, stack = [], {}, []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                found.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return found


def main():
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    crates = sys.argv[1:] or sorted(
        os.path.join(here, d)
        for d in os.listdir(here)
        if os.path.isfile(os.path.join(here, d, "Cargo.toml"))
        and os.path.isdir(os.path.join(here, d, "src"))
    )
    bad = 0
    for crate in crates:
        for loop in cycles(edges(modules(os.path.join(crate, "src")))):
            print(f"import cycle in {os.path.basename(crate)}: {' -> '.join(loop)}")
            bad += 1
    print(f"module import cycles: {bad} in {len(crates)} crates")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
