//! The folders of `low_level/src` import each other one way only, as `docs/architecture.md`
//! draws them, and no two modules import each other in a circle (unit tests included).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// What each folder may import (besides the leaves `error`, `device` and `compare`).
const ALLOWED: &[(&str, &[&str])] = &[
    ("cpu", &[]),
    ("transforms", &[]),
    ("model", &["cpu"]),
    ("exec", &["cpu", "model"]),
    ("video", &[]),
    ("lerobot", &["model", "transforms", "video"]),
    ("policy", &["exec", "lerobot", "model", "transforms"]),
    ("serving", &["policy", "transforms"]),
    ("train", &["cpu", "lerobot", "model", "transforms"]),
    (
        "tools",
        &[
            "cpu",
            "exec",
            "lerobot",
            "model",
            "policy",
            "train",
            "transforms",
        ],
    ),
];
const LEAVES: &[&str] = &["error", "device", "compare"];

/// The names `lib.rs` re-exports at the crate root, with the folder each comes from.
fn root_names(src: &Path) -> BTreeMap<String, String> {
    let lib = std::fs::read_to_string(src.join("lib.rs")).unwrap();
    let mut out = BTreeMap::new();
    for line in lib.lines().filter_map(|l| l.strip_prefix("pub use ")) {
        let line = line.trim_end_matches(';');
        let folder = line.split("::").next().unwrap().to_string();
        let names = match line.split_once("::{") {
            Some((_, names)) => names.trim_end_matches('}').to_string(),
            None => line.rsplit("::").next().unwrap().to_string(),
        };
        for n in names.split(',') {
            out.insert(n.trim().to_string(), folder.clone());
        }
    }
    out
}

/// Each module (a file, as `folder::file`) with the modules its `crate::` paths name.
fn imports() -> BTreeMap<String, BTreeSet<String>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let roots = root_names(&src);
    let mut files = Vec::new();
    let mut dirs = vec![src.clone()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                files.push(p);
            }
        }
    }
    let mut out = BTreeMap::new();
    for f in files {
        let rel = f.strip_prefix(&src).unwrap().with_extension("");
        let mut parts: Vec<String> = rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        if matches!(parts.last().map(String::as_str), Some("mod" | "lib")) {
            parts.pop();
        }
        if parts.is_empty() {
            continue; // lib.rs re-exports everything
        }
        let text = std::fs::read_to_string(&f).unwrap();
        let mut names = BTreeSet::new();
        for line in text.lines() {
            let code = line.split("//").next().unwrap_or("");
            let mut rest = code;
            while let Some(i) = rest.find("crate::") {
                rest = &rest[i + "crate::".len()..];
                let path: String = rest
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
                    .collect();
                let segs: Vec<&str> = path.split("::").filter(|s| !s.is_empty()).collect();
                // `folder::module` where the folder has modules, else the top module; a name
                // the crate root re-exports counts as its folder.
                if let Some(first) = segs.first() {
                    if let Some(folder) = roots.get(*first) {
                        names.insert(folder.clone());
                        continue;
                    }
                    let module = match segs.get(1) {
                        Some(second)
                            if src.join(first).join(format!("{second}.rs")).exists()
                                || src.join(first).join(second).is_dir() =>
                        {
                            format!("{first}::{second}")
                        }
                        _ => first.to_string(),
                    };
                    names.insert(module);
                }
            }
        }
        out.insert(parts.join("::"), names);
    }
    out
}

#[test]
fn folders_import_downwards_only() {
    let allowed: BTreeMap<&str, &[&str]> = ALLOWED.iter().copied().collect();
    let mut wrong = Vec::new();
    for (module, names) in imports() {
        let folder = module.split("::").next().unwrap().to_string();
        let Some(may) = allowed.get(folder.as_str()) else {
            assert!(
                LEAVES.contains(&folder.as_str()),
                "{folder}: a folder the layering does not list (add it to ALLOWED and to \
                 docs/architecture.md)"
            );
            continue;
        };
        for n in names {
            let top = n.split("::").next().unwrap();
            if top != folder && !LEAVES.contains(&top) && !may.contains(&top) {
                wrong.push(format!("{module} imports {n}"));
            }
        }
    }
    assert!(wrong.is_empty(), "imports against the layering: {wrong:#?}");
}

#[test]
fn no_modules_import_each_other_in_a_circle() {
    let g = imports();
    // A module's imports that are modules themselves (a folder counts as its mod.rs).
    let edges: BTreeMap<&str, Vec<&str>> = g
        .iter()
        .map(|(m, ns)| {
            let to = ns
                .iter()
                .filter(|n| n.as_str() != m.as_str() && g.contains_key(n.as_str()))
                .filter(|n| !m.starts_with(&format!("{n}::")))
                .map(String::as_str)
                .collect();
            (m.as_str(), to)
        })
        .collect();
    // Depth-first search for a back edge.
    fn visit<'a>(
        m: &'a str,
        edges: &BTreeMap<&'a str, Vec<&'a str>>,
        state: &mut BTreeMap<&'a str, u8>,
        path: &mut Vec<&'a str>,
    ) -> Option<Vec<String>> {
        match state.get(m) {
            Some(2) => return None,
            Some(1) => {
                let i = path.iter().position(|p| *p == m).unwrap();
                return Some(path[i..].iter().map(|s| s.to_string()).collect());
            }
            _ => {}
        }
        state.insert(m, 1);
        path.push(m);
        for &n in edges.get(m).map_or(&[][..], |v| v.as_slice()) {
            if let Some(cycle) = visit(n, edges, state, path) {
                return Some(cycle);
            }
        }
        path.pop();
        state.insert(m, 2);
        None
    }
    let mut state = BTreeMap::new();
    for &m in edges.keys() {
        if let Some(cycle) = visit(m, &edges, &mut state, &mut Vec::new()) {
            panic!("modules importing each other in a circle: {cycle:?}");
        }
    }
}
