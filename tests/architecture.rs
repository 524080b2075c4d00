//! The crate's modules depend on each other one way (ARCHITECTURE.md): this reads the sources
//! and fails on any cycle, among the top-level modules and among the files of each directory
//! module (`src/kernels/`, `src/service/`, `src/map/` ...), naming the modules on it. Test modules are left out (they may call whatever they check).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Every `.rs` file under `dir`.
fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("src/ is readable") {
        let path = entry.expect("a directory entry").path();
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The file's text before its first `#[cfg(test)]`, comments removed.
fn code(path: &Path) -> String {
    let text = std::fs::read_to_string(path).expect("a readable source file");
    let text = text.split("#[cfg(test)]").next().unwrap_or("");
    text.lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The names following `prefix` in `text`: `crate::a::b` and `crate::{a, b::c}` give `a`, `b`.
fn referenced(text: &str, prefix: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    for part in text.split(prefix).skip(1) {
        if let Some(group) = part.strip_prefix('{') {
            // Only the group's first level: `{a, b::{c, d}}` names a and b.
            let mut depth = 1;
            let mut item = String::new();
            for c in group.chars() {
                match c {
                    '{' => depth += 1,
                    '}' => depth -= 1,
                    _ => {}
                }
                if depth == 0 || (depth == 1 && c == ',') {
                    let name = ident(item.trim());
                    if !name.is_empty() && name != "self" {
                        out.insert(name);
                    }
                    item.clear();
                    if depth == 0 {
                        break;
                    }
                    continue;
                }
                if depth == 1 {
                    item.push(c);
                }
            }
        } else {
            let name = ident(part);
            if !name.is_empty() {
                out.insert(name);
            }
        }
    }
    out
}

/// A cycle of `graph`, if it has one.
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        node: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        done: &mut BTreeSet<String>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        if let Some(at) = path.iter().position(|n| n == node) {
            let mut cycle = path[at..].to_vec();
            cycle.push(node.to_string());
            return Some(cycle);
        }
        if done.contains(node) {
            return None;
        }
        path.push(node.to_string());
        for next in graph.get(node).into_iter().flatten() {
            if let Some(c) = visit(next, graph, done, path) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(node.to_string());
        None
    }
    let mut done = BTreeSet::new();
    for node in graph.keys() {
        if let Some(c) = visit(node, graph, &mut done, &mut Vec::new()) {
            return Some(c);
        }
    }
    None
}

#[test]
fn modules_depend_on_each_other_one_way() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&root, &mut files);
    let mut top: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    // Per directory module, its files' references to each other.
    let mut within: BTreeMap<String, BTreeMap<String, BTreeSet<String>>> = BTreeMap::new();
    for file in &files {
        let rel = file.strip_prefix(&root).expect("under src/");
        let parts: Vec<String> = rel
            .iter()
            .map(|p| p.to_string_lossy().trim_end_matches(".rs").to_string())
            .collect();
        if parts[0] == "bin" || parts[0] == "lib" {
            continue;
        }
        let module = parts[0].clone();
        let text = code(file);
        let used = referenced(&text, "crate::");
        let entry = top.entry(module.clone()).or_default();
        entry.extend(used.iter().filter(|m| **m != module).cloned());
        if parts.len() == 2 && parts[1] != "mod" {
            let mut deps = referenced(&text, "super::");
            deps.extend(referenced(&text, &format!("crate::{module}::")));
            deps.remove(&parts[1]);
            within
                .entry(module.clone())
                .or_default()
                .insert(parts[1].clone(), deps);
        }
    }
    assert!(top.len() > 10, "found only {:?}", top.keys());
    if let Some(cycle) = find_cycle(&top) {
        panic!(
            "modules import each other in a circle: {}",
            cycle.join(" -> ")
        );
    }
    for module in ["kernels", "service", "map", "local", "geometry"] {
        assert!(
            within.contains_key(module),
            "no files found under src/{module}/"
        );
    }
    assert!(
        within["kernels"].len() >= 8,
        "found only {:?}",
        within["kernels"].keys()
    );
    for (module, files) in &mut within {
        let names: BTreeSet<String> = files.keys().cloned().collect();
        for deps in files.values_mut() {
            deps.retain(|d| names.contains(d));
        }
        if let Some(cycle) = find_cycle(files) {
            panic!(
                "files of src/{module}/ import each other in a circle: {}",
                cycle.join(" -> ")
            );
        }
    }
    // The shared compute depends on nothing else of the crate.
    let outside: Vec<&String> = top["kernels"].iter().filter(|m| *m != "kernels").collect();
    assert!(outside.is_empty(), "kernels/ depends on {outside:?}");
}

#[test]
fn the_cycle_finder_finds_cycles() {
    let graph = |edges: &[(&str, &str)]| {
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (a, b) in edges {
            g.entry(a.to_string()).or_default().insert(b.to_string());
        }
        g
    };
    assert_eq!(
        find_cycle(&graph(&[("a", "b"), ("b", "c"), ("a", "c")])),
        None
    );
    let c = find_cycle(&graph(&[("a", "b"), ("b", "c"), ("c", "a")])).unwrap();
    assert_eq!(c.first(), c.last());
    assert_eq!(c.len(), 4);
    let names = referenced(
        "use crate::{a::x, b, c::{d, e}};\nuse crate::f::g;",
        "crate::",
    );
    assert_eq!(names.into_iter().collect::<Vec<_>>(), ["a", "b", "c", "f"]);
}
