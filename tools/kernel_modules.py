#!/usr/bin/env python3
"""The module graph of candle-radet's kernels, from their `use` lines and paths.

    tools/kernel_modules.py [candle-radet/src/kernels]

Prints each module's dependencies on its siblings (test modules and comments
left out) and any import cycle; exits 1 if there is one. A module's use of its
own children (dispatching down to them) is not a cycle; the root `mod.rs` is
the facade that re-exports, so uses of it are not counted.
"""
import re, os, sys
root = sys.argv[1] if len(sys.argv) > 1 else 'candle-radet/src/kernels'
mods = {}
for dp, _, fs in os.walk(root):
    for f in fs:
        if not f.endswith('.rs'): continue
        p = os.path.join(dp, f)
        rel = os.path.relpath(p, root)[:-3]
        parts = rel.split('/')
        if parts[-1] == 'mod': parts = parts[:-1]
        mods['::'.join(parts) or 'kernels'] = p
def strip_tests(s):
    i = s.find('#[cfg(test)]\nmod tests')
    return s if i < 0 else s[:i]
names = set(mods)
edges = {}
for m, p in mods.items():
    s = strip_tests(open(p).read())
    s = re.sub(r'//.*', '', s)
    deps = set()
    me = [] if m == 'kernels' else m.split('::')
    for mm in re.finditer(r'(crate::kernels|super(?:::super)*|self)::([a-z_0-9]+(?:::[a-z_0-9]+)*)', s):
        base, path = mm.group(1), mm.group(2).split('::')
        if base == 'crate::kernels': start = []
        elif base == 'self': start = me if p.endswith('mod.rs') else me[:-1] if False else me
        else:
            ups = base.count('super')
            # file module: super is parent; mod.rs: same
            start = me[:len(me)-ups]
        full = start + path
        # longest prefix that is a module
        for k in range(len(full), 0, -1):
            cand = '::'.join(full[:k])
            if cand in names and cand != m:
                deps.add(cand); break
    # `use super::{a, b}` groups
    for mm in re.finditer(r'use (crate::kernels|super(?:::super)*)::\{([^}]*)\}', s):
        base = mm.group(1)
        start = [] if base == 'crate::kernels' else me[:len(me)-base.count('super')]
        for item in mm.group(2).split(','):
            item = item.strip().split('::')[0]
            cand = '::'.join(start + [item])
            if cand in names and cand != m: deps.add(cand)
    # parent module declaring children is not a use-dependency
    edges[m] = sorted(d for d in deps)
# mod.rs (kernels) re-exports: ignore edges from 'kernels' root (it is the facade)
for m in sorted(edges): print(f"{m:20} -> {', '.join(edges[m])}")
# cycle detection excluding the root facade and parents' `mod` declarations
g = {m: [d for d in ds if d != 'kernels'] for m, ds in edges.items() if m != 'kernels'}
def is_ancestor(a, b): return b.startswith(a + '::')
g = {m: [d for d in ds if not is_ancestor(m, d)] for m, ds in g.items()}  # parent's uses of its children = dispatch downwards
color = {}; cyc = []
def dfs(u, st):
    color[u] = 1; st.append(u)
    for v in g.get(u, []):
        if color.get(v) == 1: cyc.append(st[st.index(v):] + [v])
        elif not color.get(v): dfs(v, st)
    st.pop(); color[u] = 2
for m in g:
    if not color.get(m): dfs(m, [])
print("cycles:", cyc if cyc else "none")
sys.exit(1 if cyc else 0)
