#!/usr/bin/env python3
"""Import circles between the files of a Rust crate's `src/`.

Every `crate::a::b::Name` path (in `use` items and in code) is resolved to the file that defines
`Name`'s module, following `pub use` re-exports of `mod.rs` files. A file's own submodules do not
count against it (a module owns its children), so what is left are circles between siblings or
across modules: prints each strongly connected group of files and exits 1 when there is any.

    python3 scripts/module_cycles.py [SRC]
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

PATH = re.compile(r"\bcrate((?:::[A-Za-z_][A-Za-z0-9_]*)++)(?!::\{)")
USE_GROUP = re.compile(r"\buse\s+crate::([A-Za-z0-9_:]*)\{([^;]*)\};", re.DOTALL)
REEXPORT = re.compile(r"\bpub(?:\([a-z]+\))?\s+use\s+([A-Za-z0-9_:]+)(?:::\{([^;]*)\}|::([A-Za-z0-9_]+))\s*;", re.DOTALL)


def module_files(src: Path) -> dict[tuple[str, ...], Path]:
    """Module path -> file (`lib.rs` is the root)."""
    mods: dict[tuple[str, ...], Path] = {}
    for f in src.rglob("*.rs"):
        rel = f.relative_to(src)
        if rel.parts[0] == "bin":
            continue
        parts = list(rel.with_suffix("").parts)
        if parts[-1] in ("mod", "lib"):
            parts = parts[:-1]
        mods[tuple(parts)] = f
    return mods


def strip_comments(text: str) -> str:
    text = re.sub(r"//[^\n]*", "", text)
    return re.sub(r"/\*.*?\*/", "", text, flags=re.DOTALL)


def reexports(mods: dict[tuple[str, ...], Path]) -> dict[tuple[str, ...], dict[str, tuple[str, ...]]]:
    """For each module, names it re-exports from its children: name -> child module path."""
    out: dict[tuple[str, ...], dict[str, tuple[str, ...]]] = {}
    for m, f in mods.items():
        names: dict[str, tuple[str, ...]] = {}
        for base, group, single in REEXPORT.findall(strip_comments(f.read_text())):
            parts = [p for p in base.split("::") if p]
            if parts and parts[0] == "crate":
                target = tuple(parts[1:])
            elif parts and parts[0] == "self":
                target = m + tuple(parts[1:])
            else:
                target = m + tuple(parts)
            items = [single] if single else [i.strip().split(" as ")[-1] for i in group.split(",")]
            for item in items:
                if item:
                    names[item.split("::")[-1]] = target
        out[m] = names
    return out


def resolve(path: tuple[str, ...], mods, reex) -> tuple[str, ...] | None:
    """The deepest module of `path` that has a file, following re-exports of the next name."""
    for n in range(len(path), 0, -1):
        m = path[:n]
        if m in mods:
            rest = path[n:]
            if rest and rest[0] in reex.get(m, {}):
                target = reex[m][rest[0]]
                if target != m and target in mods:
                    return resolve(target + rest[1:], mods, reex) or target
            return m
    return None


def edges(mods, reex) -> dict[tuple[str, ...], set[tuple[str, ...]]]:
    graph: dict[tuple[str, ...], set[tuple[str, ...]]] = {m: set() for m in mods}
    for m, f in mods.items():
        text = strip_comments(f.read_text())
        paths = [tuple(p.strip(":").split("::")) for p in PATH.findall(text)]
        for base, group in USE_GROUP.findall(text):
            base_parts = tuple(p for p in base.split("::") if p)
            for item in re.split(r",(?![^{]*\})", group):
                item = item.strip().split(" as ")[0].replace("{", "").replace("}", "")
                first = item.split(",")[0].strip()
                if first and first != "self":
                    paths.append(base_parts + tuple(first.split("::")))
                else:
                    paths.append(base_parts)
        for p in paths:
            target = resolve(p, mods, reex)
            # A module's own children and ancestors are its parts, not its dependencies.
            if target is None or target[: len(m)] == m or m[: len(target)] == target:
                continue
            graph[m].add(target)
    return graph


def cycles(graph) -> list[list[tuple[str, ...]]]:
    """Strongly connected components with more than one file (Tarjan)."""
    index: dict = {}
    low: dict = {}
    stack: list = []
    on: set = set()
    out: list = []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
    for v in graph:
        if v not in index:
            visit(v)
    return out


def main() -> int:
    src = Path(sys.argv[1] if len(sys.argv) > 1 else "src")
    mods = module_files(src)
    graph = edges(mods, reexports(mods))
    found = cycles(graph)
    name = lambda m: str(mods[m].relative_to(src))
    for comp in found:
        members = set(comp)
        print("circle: " + ", ".join(name(m) for m in comp))
        for m in comp:
            for t in sorted(graph[m] & members):
                print(f"  {name(m)} -> {name(t)}")
    print(f"{len(found)} import circle(s) among {len(mods)} files")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
