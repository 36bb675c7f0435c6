#!/usr/bin/env python3
"""The library's public surface from rustdoc's JSON: every public item and the paths it can be
named by (items at more than one path are printed), and the crate's types that public
signatures mention but no public path names. Needs a nightly rustdoc (JSON output):

    CARGO_TARGET_DIR=target/nightly cargo +nightly rustdoc -p d3fields --lib -- \
        -Z unstable-options --output-format json
    python3 scripts/public_paths.py target/nightly/doc/d3fields.json
"""
import json, sys, collections
d = json.load(open(sys.argv[1]))
idx = d["index"]
paths = collections.defaultdict(list)
def get(i): return idx.get(str(i))
seen_mod = set()
def walk(mod_id, prefix):
    m = get(mod_id)
    if m is None: return
    items = m["inner"]["module"]["items"]
    for it in items:
        x = get(it)
        if x is None: continue
        if x.get("visibility") != "public": continue
        inner = x["inner"]
        if "use" in inner:
            u = inner["use"]
            tid = u.get("id")
            if tid is None: continue
            t = get(tid)
            if t is None or t.get("crate_id") != 0: continue
            if u["is_glob"]:
                walk(tid, prefix)  # glob re-export
                continue
            name = u["name"]
            record(tid, t, prefix + "::" + name)
        else:
            record(it, x, prefix + "::" + x["name"])
def record(tid, t, path):
    kind = next(iter(t["inner"]))
    if kind == "module":
        paths[tid].append(path)
        key = (tid, path)
        if key in seen_mod: return
        seen_mod.add(key)
        walk(tid, path)
    elif kind in ("impl",): return
    else:
        paths[tid].append(path)
walk(d["root"], "d3fields")
multi = {k: v for k, v in paths.items() if len(set(v)) > 1}
kinds = collections.Counter()
for k, v in paths.items():
    kinds[next(iter(get(k)["inner"]))] += 1
print("items:", len(paths), dict(kinds))
print("with more than one path:", len(multi))
for k, v in sorted(multi.items(), key=lambda kv: kv[1][0]):
    print("  " + "  |  ".join(sorted(set(v))))

# Types named in public signatures that a user cannot name.
reach = set(int(k) if str(k).isdigit() else k for k in paths)
reach_s = set(str(k) for k in paths)
def refs(obj, out):
    if isinstance(obj, dict):
        if "path" in obj and "id" in obj and isinstance(obj.get("id"), int) and "args" in obj:
            out.add(obj["id"])
        for v in obj.values(): refs(v, out)
    elif isinstance(obj, list):
        for v in obj: refs(v, out)
def members(i, acc):
    x = get(i)
    if x is None or str(i) in acc: return
    acc.add(str(i))
    inner = x["inner"]
    kind = next(iter(inner))
    body = inner[kind]
    if kind in ("struct","enum","union","trait"):
        ids = []
        if kind == "struct":
            k = body.get("kind", {})
            if isinstance(k, dict):
                for v in k.values():
                    if isinstance(v, dict): ids += v.get("fields", [])
                    elif isinstance(v, list): ids += [f for f in v if f is not None]
        if kind == "enum": ids += body.get("variants", [])
        if kind == "trait": ids += body.get("items", [])
        for imp in body.get("impls", []):
            im = get(imp)
            if im and im["inner"]["impl"].get("trait") is None:
                ids += [j for j in im["inner"]["impl"]["items"] if get(j) and get(j).get("visibility") == "public"]
        for j in ids: members(j, acc)
    if kind == "variant":
        k = body.get("kind", {})
        if isinstance(k, dict):
            for v in k.values():
                if isinstance(v, dict): 
                    for f in v.get("fields", []): members(f, acc)
                elif isinstance(v, list):
                    for f in v:
                        if f is not None: members(f, acc)
acc = set()
for k in list(paths): members(k, acc)
missing = collections.defaultdict(set)
for i in acc:
    x = get(i); out = set()
    refs(x["inner"], out)
    for r in out:
        t = get(r)
        if t is not None and t.get("crate_id") == 0 and str(r) not in reach_s:
            missing[t["name"]].add(x["name"])
print("types in public signatures with no public path:", len(missing))
for n, users in sorted(missing.items()):
    print("  ", n, "<-", ", ".join(sorted(users))[:150])
