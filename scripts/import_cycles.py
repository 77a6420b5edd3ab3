#!/usr/bin/env python3
"""Import cycles between the source files of each crate (scripts/lint.sh runs it; exit 1 on any).

A file's edges are the modules it names through `crate::...`, `super::...` or a sibling/child module
path in a `use` or an inline path, each resolved to the file that defines that module. A child naming
its ancestors (`super::Item`, the parent's own namespace) is not an edge; everything else is, so
`engine/load.rs -> native/mod.rs -> engine/mod.rs -> engine/load.rs` is a cycle: a newcomer cannot read
one of those files without the others.

usage: import_cycles.py [CRATE_SRC_DIR ...]   (default: every crate's src/ in the workspace)
"""
import os
import re
import sys


def module_files(src):
    """{module path tuple: file} for a crate's src dir."""
    mods = {}
    for dirpath, _, files in os.walk(src):
        for f in files:
            if not f.endswith(".rs"):
                continue
            full = os.path.join(dirpath, f)
            rel = os.path.relpath(full, src)[:-3].split(os.sep)
            if rel[-1] in ("mod", "lib", "main"):
                rel = rel[:-1]
            if rel and rel[0] == "bin":
                continue
            mods[tuple(rel)] = full
    return mods


def strip(text):
    text = re.sub(r"//[^\n]*", "", text)
    text = re.sub(r'"(\\.|[^"\\])*"', '""', text)
    # Drop `#[cfg(test)] mod tests { ... }` bodies: tests may reach anywhere.
    m = re.search(r"#\[cfg\(test\)\]\s*mod\s+\w+\s*\{", text)
    if m:
        text = text[: m.start()]
    return text


def paths_in(text):
    """Every `a::b::c` path, with `use` groups expanded one level."""
    out = []
    for m in re.finditer(r"\buse\s+([^;]+);", text):
        body = re.sub(r"\s+", "", m.group(1))
        g = re.match(r"(.*)::\{(.*)\}$", body)
        if g:
            for part in split_top(g.group(2)):
                out.append(g.group(1) + "::" + part)
        else:
            out.append(body)
    for m in re.finditer(r"\b((?:crate|super|self)(?:::\w+)+)", text):
        out.append(m.group(1))
    return out


def split_top(s):
    parts, depth, cur = [], 0, ""
    for c in s:
        if c == "{":
            depth += 1
        elif c == "}":
            depth -= 1
        if c == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += c
    if cur:
        parts.append(cur)
    return [re.sub(r"::\{.*", "", p) for p in parts if p]


def resolve(mod, path, mods):
    segs = [s for s in path.split("::") if s]
    if not segs:
        return None
    if segs[0] == "crate":
        base, segs = (), segs[1:]
    elif segs[0] == "self":
        base, segs = mod, segs[1:]
    elif segs[0] == "super":
        base = mod
        while segs and segs[0] == "super":
            base, segs = base[:-1], segs[1:]
    elif mod + (segs[0],) in mods:
        base = mod
    else:
        return None
    target = base
    for s in segs:
        if target + (s,) in mods:
            target = target + (s,)
        else:
            break
    return target


def cycles(src):
    mods = module_files(src)
    edges = {m: set() for m in mods}
    for mod, f in mods.items():
        text = strip(open(f, encoding="utf-8").read())
        for p in paths_in(text):
            t = resolve(mod, p, mods)
            if t is None or t == mod or mod[: len(t)] == t:
                continue  # itself, or an ancestor's namespace
            edges[mod].add(t)
    # Tarjan's strongly connected components
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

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
                out.append(sorted(mods[c] for c in comp))

    sys.setrecursionlimit(10000)
    for v in mods:
        if v not in index:
            visit(v)
    return out


def main():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    srcs = sys.argv[1:] or sorted(
        os.path.join(root, d, "src")
        for d in os.listdir(root)
        if os.path.isfile(os.path.join(root, d, "Cargo.toml")) and os.path.isdir(os.path.join(root, d, "src"))
    )
    found = []
    for src in srcs:
        found += cycles(src)
    for comp in found:
        print("import cycle between: " + ", ".join(os.path.relpath(f, root) for f in comp))
    if found:
        print(f"{len(found)} import cycle(s): move what both sides need into a module of its own")
        return 1
    print(f"import cycles: none in {len(srcs)} crates")
    return 0


if __name__ == "__main__":
    sys.exit(main())
