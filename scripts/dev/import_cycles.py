#!/usr/bin/env python3
"""File-level import cycles in a Rust crate's `src/` tree.

Every `crate::`/`super::`/`self::` (and, from the binary, `<libname>::`) path in a file's non-test code is
resolved to the file that defines the named item, following `pub use` re-exports to the defining file. A
`mod x;` declaration and a parent's `pub use child::Item` re-export are not dependencies of the parent. The
strongly connected components of the resulting file graph are the cycles; exit status 1 when there is one.

Usage: import_cycles.py [SRC_DIR] [--lib-name NAME] [--edges]
"""

import os
import re
import sys
from collections import defaultdict

ITEM_RE = re.compile(
    r"^\s*(?:pub(?:\([^)]*\))?\s+)?(?:unsafe\s+|async\s+|const\s+(?=fn)|extern\s+\"C\"\s+)*"
    r"(?:fn|struct|enum|trait|type|const|static|union|mod)\s+([A-Za-z_]\w*)",
    re.M,
)
MACRO_RE = re.compile(r"^\s*macro_rules!\s*([A-Za-z_]\w*)", re.M)
USE_RE = re.compile(r"^\s*(pub(?:\([^)]*\))?\s+)?use\s+([^;]+);", re.M)
MOD_DECL_RE = re.compile(r"^\s*(?:pub(?:\([^)]*\))?\s+)?mod\s+([A-Za-z_]\w*)\s*;", re.M)


def strip_comments_and_strings(src):
    out, i, n = [], 0, len(src)
    while i < n:
        c = src[i]
        if src.startswith("//", i):
            j = src.find("\n", i)
            i = n if j < 0 else j
        elif src.startswith("/*", i):
            depth, i = 1, i + 2
            while i < n and depth:
                if src.startswith("/*", i):
                    depth, i = depth + 1, i + 2
                elif src.startswith("*/", i):
                    depth, i = depth - 1, i + 2
                else:
                    i += 1
        elif c == "r" and re.match(r'r#*"', src[i:i + 10]) and (i == 0 or not (src[i - 1].isalnum() or src[i - 1] == "_")):
            m = re.match(r'r(#*)"', src[i:])
            end = '"' + m.group(1)
            j = src.find(end, i + len(m.group(0)))
            out.append('""')
            i = n if j < 0 else j + len(end)
        elif c == '"':
            j = i + 1
            while j < n and src[j] != '"':
                j += 2 if src[j] == "\\" else 1
            out.append('""')
            i = j + 1
        elif c == "'" and re.match(r"'(\\.|[^\\'])'", src[i:i + 4]):
            m = re.match(r"'(\\.|[^\\'])'", src[i:])
            out.append("' '")
            i += len(m.group(0))
        else:
            out.append(c)
            i += 1
    return "".join(out)


def strip_test_modules(code):
    """Removes `#[cfg(test)] mod name { ... }` blocks (their imports are not the file's dependencies)."""
    while True:
        m = re.search(r"#\[cfg\(test\)\]\s*(?:#\[[^\]]*\]\s*)*(?:pub(?:\([^)]*\))?\s+)?mod\s+\w+\s*\{", code)
        if not m:
            return code
        depth, j = 1, m.end()
        while j < len(code) and depth:
            depth += {"{": 1, "}": -1}.get(code[j], 0)
            j += 1
        code = code[: m.start()] + code[j:]


def expand_use_tree(tree):
    """`a::{b, c::{d, e as f}}` -> [(['a','b'], 'b'), (['a','c','d'], 'd'), (['a','c','e'], 'f')]."""
    tree = re.sub(r"\s+", "", tree)

    def split_top(s):
        parts, depth, cur = [], 0, ""
        for ch in s:
            if ch == "{":
                depth += 1
            elif ch == "}":
                depth -= 1
            if ch == "," and depth == 0:
                parts.append(cur)
                cur = ""
            else:
                cur += ch
        if cur:
            parts.append(cur)
        return parts

    def rec(prefix, s):
        b = s.find("{")
        if b >= 0:
            head = s[:b].rstrip(":")
            head_segs = [x for x in head.split("::") if x] if head else []
            inner = s[b + 1 : s.rfind("}")]
            res = []
            for part in split_top(inner):
                res.extend(rec(prefix + head_segs, part))
            return res
        segs = [x for x in s.split("::") if x]
        if not segs:
            return []
        if segs[-1] == "self":
            segs = segs[:-1]
            return [(prefix + segs, (prefix + segs)[-1] if prefix + segs else None)]
        return [(prefix + segs, segs[-1])]

    return rec([], tree)


def parse_use(text):
    # Normalise ` as ` before whitespace removal.
    aliases = []
    text = re.sub(r"\s+as\s+", "@AS@", text)
    for segs, name in expand_use_tree(text):
        alias = name
        if segs and "@AS@" in segs[-1]:
            last, alias = segs[-1].split("@AS@")
            segs = segs[:-1] + [last]
        aliases.append((segs, alias))
    return aliases


class Crate:
    def __init__(self, src_dir, root_file, name):
        self.src_dir = src_dir
        self.name = name
        self.mods = {}  # module path tuple -> file
        self.file_mod = {}  # file -> module path tuple
        self.code = {}
        self.items = defaultdict(set)
        self.reexports = defaultdict(dict)  # file -> name -> absolute segs
        self.glob_reexports = defaultdict(list)
        self.walk(root_file, ())

    def walk(self, f, modpath):
        if not os.path.exists(f) or f in self.file_mod:
            return
        self.mods[modpath] = f
        self.file_mod[f] = modpath
        with open(f, encoding="utf-8") as fh:
            code = strip_test_modules(strip_comments_and_strings(fh.read()))
        self.code[f] = code
        self.items[f] = set(ITEM_RE.findall(code)) | set(MACRO_RE.findall(code))
        base = os.path.dirname(f)
        stem = os.path.splitext(os.path.basename(f))[0]
        if stem not in ("mod", "lib", "main"):
            base = os.path.join(base, stem)
        for child in MOD_DECL_RE.findall(code):
            for cand in (os.path.join(base, child + ".rs"), os.path.join(base, child, "mod.rs")):
                if os.path.exists(cand):
                    self.walk(cand, modpath + (child,))
                    break

    def absolute(self, f, segs):
        """Turns a path written in file f into (crate, absolute segments), or None if external."""
        modpath = self.file_mod[f]
        if not segs:
            return None
        head = segs[0]
        if head == "crate":
            return self, list(segs[1:])
        if head == "self":
            return self, list(modpath) + list(segs[1:])
        if head == "super":
            mp, rest = list(modpath), list(segs)
            while rest and rest[0] == "super":
                mp, rest = mp[:-1], rest[1:]
            return self, mp + rest
        if head in self.externs:
            return self.externs[head], list(segs[1:])
        if (tuple(modpath) + (head,)) in self.mods:
            return self, list(modpath) + list(segs)
        return None

    def resolve(self, segs, depth=0):
        """Absolute segments -> defining file (following re-exports)."""
        mp = ()
        i = 0
        while i < len(segs) and (mp + (segs[i],)) in self.mods:
            mp = mp + (segs[i],)
            i += 1
        f = self.mods.get(mp)
        if f is None:
            return None
        if i == len(segs):
            return f
        name = segs[i]
        if name in self.items[f] or depth > 20:
            return f
        if name in self.reexports[f]:
            crate, target = self.reexports[f][name]
            r = crate.resolve(target + list(segs[i + 1 :]), depth + 1)
            return (crate, r) if crate is not self and r else r
        for crate, g in self.glob_reexports[f]:
            r = crate.resolve(g + [name], depth + 1)
            if r and r != crate.mods.get(tuple(g)):
                return r
        return f


def build(src_dir, lib_name):
    crates = []
    lib = os.path.join(src_dir, "lib.rs")
    main = os.path.join(src_dir, "main.rs")
    libc = Crate(src_dir, lib, lib_name) if os.path.exists(lib) else None
    binc = Crate(src_dir, main, "bin") if os.path.exists(main) else None
    for c in (libc, binc):
        if c:
            c.externs = {lib_name: libc} if (libc and c is binc) else {}
            crates.append(c)
    # Re-exports first, then edges.
    uses = {}
    for c in crates:
        for f, code in c.code.items():
            lst = []
            for m in USE_RE.finditer(code):
                is_pub = bool(m.group(1))
                for segs, alias in parse_use(m.group(2)):
                    a = c.absolute(f, segs)
                    if a is None:
                        continue
                    lst.append((is_pub, segs, alias, a))
                    if is_pub:
                        if alias == "*":
                            c.glob_reexports[f].append((a[0], a[1][:-1]))
                        elif alias:
                            c.reexports[f][alias] = a
            uses[(c.name, f)] = lst
    edges = defaultdict(set)
    for c in crates:
        for f, code in c.code.items():
            aliases = {}
            targets = []
            for is_pub, segs, alias, (crate, absseg) in uses[(c.name, f)]:
                if alias == "*":
                    absseg = absseg[:-1]
                t = crate.resolve(absseg)
                if isinstance(t, tuple):
                    t = t[1]
                if t is None:
                    continue
                if tuple(absseg) in crate.mods:
                    aliases[alias] = (crate, absseg)
                if is_pub:
                    continue  # a facade re-export is not a dependency of the re-exporting file
                targets.append(t)
            body = USE_RE.sub("", code)
            for m in re.finditer(r"(?<![\w:])((?:[A-Za-z_]\w*::)+[A-Za-z_]\w*)", body):
                segs = m.group(1).split("::")
                if segs[0] in aliases:
                    crate, base = aliases[segs[0]]
                    absseg = (crate, base + segs[1:])
                else:
                    absseg = c.absolute(f, segs)
                if absseg is None:
                    continue
                crate, a = absseg
                t = crate.resolve(a)
                if isinstance(t, tuple):
                    t = t[1]
                if t:
                    targets.append(t)
            for t in targets:
                if t != f:
                    edges[f].add(t)
    return edges


def sccs(edges):
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    nodes = set(edges) | {t for ts in edges.values() for t in ts}
    sys.setrecursionlimit(10000)

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                strong(w)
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

    for v in sorted(nodes):
        if v not in index:
            strong(v)
    return out


def one_cycle(edges, comp):
    comp_set = set(comp)
    start = comp[0]
    prev = {start: None}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(edges.get(v, ())):
            if w == start:
                path = [v]
                while prev[path[-1]] is not None:
                    path.append(prev[path[-1]])
                return list(reversed(path)) + [start]
            if w in comp_set and w not in prev:
                prev[w] = v
                queue.append(w)
    return comp


def main():
    args = [a for a in sys.argv[1:]]
    show_edges = "--edges" in args
    lib_name = "videovla"
    if "--lib-name" in args:
        lib_name = args[args.index("--lib-name") + 1]
    pos = [a for a in args if not a.startswith("--") and a != lib_name]
    src = pos[0] if pos else "src"
    edges = build(src, lib_name)
    rel = lambda p: os.path.relpath(p, os.path.dirname(os.path.abspath(src)) or ".")
    if show_edges:
        for f in sorted(edges):
            for t in sorted(edges[f]):
                print(f"{rel(f)} -> {rel(t)}")
    comps = sccs(edges)
    if not comps:
        nfiles = len(set(edges) | {t for ts in edges.values() for t in ts})
        print(f"no import cycles between files ({nfiles} files with imports, {sum(len(v) for v in edges.values())} edges)")
        return 0
    for comp in comps:
        cyc = one_cycle(edges, comp)
        print(f"cycle among {len(comp)} files: " + " -> ".join(rel(p) for p in cyc))
        if len(comp) > len(cyc) - 1:
            print("  component: " + ", ".join(rel(p) for p in comp))
    return 1


if __name__ == "__main__":
    sys.exit(main())
