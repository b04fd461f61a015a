//! The module graph of every library crate has no cycle: no module imports a module that
//! imports it back, directly or through others. An edge is a `crate::`, `super::` or
//! child-module path (`mod x;` then `x::…`, as in `pub use x::Y`) in a module's code; comments
//! and what follows `#[cfg(test)]` are left out (tests may reach anywhere). One kind of cycle is
//! the facade every `mod.rs` is, and is allowed: a module that re-exports its children's items
//! while the children use the parent's (`transport` and `transport::inlet`), i.e. a cycle whose
//! modules all lie inside one of them, other than the crate root. A cycle through a re-export
//! is still found: `transport` naming `crate::wire::Header` and `wire::header` naming
//! `crate::transport` is the cycle `transport -> wire -> wire::header -> transport`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const CRATES: [&str; 5] = ["common", "actor", "replay", "learner", "launch"];

/// `src/a/b.rs` and `src/a/b/mod.rs` -> `a::b`; `src/lib.rs` -> the root, "".
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file
        .strip_prefix(src)
        .expect("under src")
        .with_extension("");
    let mut parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if matches!(
        parts.last().map(String::as_str),
        Some("mod" | "lib" | "main")
    ) {
        parts.pop();
    }
    parts.join("::")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("dir entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            if p.file_name().is_some_and(|n| n != "bin") {
                rust_files(&p, out);
            }
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The source without comments and without what follows the first `#[cfg(test)]`.
fn code_of(text: &str) -> String {
    let text = text.split("#[cfg(test)]").next().unwrap_or("");
    let mut out = String::new();
    for line in text.lines() {
        let code = match line.find("//") {
            Some(i) if line[..i].matches('"').count() % 2 == 0 => &line[..i],
            _ => line,
        };
        out.push_str(code);
        out.push('\n');
    }
    out
}

fn ident_at(s: &[u8], mut i: usize) -> (String, usize) {
    let start = i;
    while i < s.len() && (s[i].is_ascii_alphanumeric() || s[i] == b'_') {
        i += 1;
    }
    (String::from_utf8_lossy(&s[start..i]).into_owned(), i)
}

/// Every path that starts at `s[i]` (after `crate::` or `super::`), with `{a, b::c}` groups
/// expanded, each as its segments.
fn paths_at(s: &[u8], i: usize, prefix: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
    let mut i = i;
    let mut path = prefix;
    loop {
        while i < s.len() && s[i].is_ascii_whitespace() {
            i += 1;
        }
        if i < s.len() && s[i] == b'{' {
            i += 1;
            loop {
                i = paths_at(s, i, path.clone(), out);
                while i < s.len() && (s[i].is_ascii_whitespace() || s[i] == b',') {
                    i += 1;
                }
                if i >= s.len() || s[i] == b'}' {
                    return i + 1;
                }
            }
        }
        let (id, j) = ident_at(s, i);
        if id.is_empty() {
            out.push(path);
            return j;
        }
        path.push(id);
        i = j;
        if s[i..].starts_with(b"::") {
            i += 2;
        } else {
            out.push(path);
            return i;
        }
    }
}

/// The modules `module` imports, from its code.
fn imports(module: &str, code: &str, modules: &BTreeSet<String>) -> BTreeSet<String> {
    let s = code.as_bytes();
    let here: Vec<String> = if module.is_empty() {
        Vec::new()
    } else {
        module.split("::").map(String::from).collect()
    };
    let mut found = BTreeSet::new();
    let children = code.split("mod ").skip(1).filter_map(|rest| {
        let (name, tail) = rest.split_at(rest.find(|c: char| !(c.is_alphanumeric() || c == '_'))?);
        tail.starts_with(';').then(|| name.to_string())
    });
    for child in children {
        let target = if module.is_empty() {
            child.clone()
        } else {
            format!("{module}::{child}")
        };
        let pattern = format!("{child}::");
        let named = code.match_indices(&pattern).any(|(i, _)| {
            i == 0 || !(s[i - 1].is_ascii_alphanumeric() || s[i - 1] == b'_' || s[i - 1] == b':')
        });
        if named && modules.contains(&target) {
            found.insert(target);
        }
    }
    for (kw, up) in [("crate::", None), ("super::", Some(1usize))] {
        let mut at = 0;
        while let Some(k) = code[at..].find(kw) {
            let i = at + k;
            at = i + kw.len();
            if i > 0 && (s[i - 1].is_ascii_alphanumeric() || s[i - 1] == b'_' || s[i - 1] == b':') {
                continue;
            }
            let mut base = if up.is_some() {
                here[..here.len().saturating_sub(1)].to_vec()
            } else {
                Vec::new()
            };
            let mut j = at;
            while up.is_some() && s[j..].starts_with(b"super::") {
                base.pop();
                j += "super::".len();
            }
            let mut paths = Vec::new();
            paths_at(s, j, base, &mut paths);
            for p in paths {
                let target = (0..=p.len())
                    .rev()
                    .map(|n| p[..n].join("::"))
                    .find(|m| modules.contains(m))
                    .unwrap_or_default();
                if target != module {
                    found.insert(target);
                }
            }
        }
    }
    found
}

/// The cycles of `graph` (strongly connected components with more than one module).
fn cycles(graph: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    // Kosaraju: finish order on the graph, then components on the reversed graph.
    fn visit(
        v: &str,
        g: &BTreeMap<String, BTreeSet<String>>,
        seen: &mut BTreeSet<String>,
        order: &mut Vec<String>,
    ) {
        if !seen.insert(v.to_string()) {
            return;
        }
        for w in g.get(v).into_iter().flatten() {
            visit(w, g, seen, order);
        }
        order.push(v.to_string());
    }
    let mut seen = BTreeSet::new();
    let mut order = Vec::new();
    for v in graph.keys() {
        visit(v, graph, &mut seen, &mut order);
    }
    let mut reversed: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (v, ws) in graph {
        for w in ws {
            reversed.entry(w.clone()).or_default().insert(v.clone());
        }
    }
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for v in order.iter().rev() {
        let mut comp = Vec::new();
        visit(v, &reversed, &mut seen, &mut comp);
        let facade = comp.iter().any(|top| {
            !top.is_empty()
                && comp
                    .iter()
                    .all(|m| m == top || m.starts_with(&format!("{top}::")))
        });
        if comp.len() > 1 && !facade {
            comp.sort();
            out.push(comp);
        }
    }
    out
}

fn graph_of(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let code: BTreeMap<String, String> = files
        .iter()
        .map(|f| {
            let text =
                std::fs::read_to_string(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            (module_of(src, f), code_of(&text))
        })
        .collect();
    let modules: BTreeSet<String> = code.keys().cloned().collect();
    code.iter()
        .map(|(m, c)| (m.clone(), imports(m, c, &modules)))
        .collect()
}

#[test]
fn the_cycle_finder_finds_a_cycle_and_reads_groups_and_super() {
    let modules: BTreeSet<String> = ["", "a", "b", "b::c", "d"].map(String::from).into();
    let a = imports("a", "use crate::{b::c::X, d};\nuse crate::a::Y;", &modules);
    assert_eq!(a, ["b::c", "d"].map(String::from).into());
    let c = imports("b::c", "use super::super::a::Z; use super::W;", &modules);
    assert_eq!(c, ["a", "b"].map(String::from).into());
    let b = imports("b", "mod c;\npub use c::Q;", &modules);
    assert_eq!(b, ["b::c"].map(String::from).into());
    let mut g = BTreeMap::new();
    g.insert("a".to_string(), a);
    g.insert("b".to_string(), b);
    g.insert("b::c".to_string(), c);
    g.insert("d".to_string(), BTreeSet::new());
    assert_eq!(
        cycles(&g),
        vec![["a", "b", "b::c"].map(String::from).to_vec()]
    );
    // Without `b::c -> a`, `b` and `b::c` are a facade: no cycle.
    g.insert("b::c".to_string(), ["b"].map(String::from).into());
    assert!(cycles(&g).is_empty());
    assert_eq!(
        code_of("use crate::a; // crate::b\n#[cfg(test)]\nuse crate::d;"),
        "use crate::a; \n"
    );
}

#[test]
fn no_module_of_a_library_crate_imports_one_that_imports_it_back() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut found = Vec::new();
    for krate in CRATES {
        for cycle in cycles(&graph_of(&root.join(krate).join("src"))) {
            found.push(format!("{krate}: {}", cycle.join(" <-> ")));
        }
    }
    assert!(found.is_empty(), "import cycles:\n{}", found.join("\n"));
}
